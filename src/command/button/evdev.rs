//! The evdev button: a key of a Linux input device (`/dev/input/eventN`), read as
//! raw `struct input_event`s stamped on CLOCK_MONOTONIC, optionally grabbed.
use super::{ButtonSource, Edge, Key};
use crate::clock::monotonic_now;
use crate::command::CommandError;
use std::fs::File;
use std::io::Read;
use std::os::unix::io::{AsRawFd, RawFd};
use std::path::Path;
use std::time::Duration;

/// `EV_KEY` from linux/input-event-codes.h.
pub const EV_KEY: u16 = 0x01;
/// Size of `struct input_event` on this platform (24 bytes on 64-bit).
pub const INPUT_EVENT_SIZE: usize = std::mem::size_of::<libc::input_event>();
// _IOW('E', 0x90, int) and _IOW('E', 0xa0, int)
const EVIOCGRAB: libc::c_ulong = 0x4004_4590;
const EVIOCSCLOCKID: libc::c_ulong = 0x4004_45a0;

/// Encodes a `struct input_event` in the kernel's byte layout (for tests and tools).
pub fn encode_input_event(at: Duration, type_: u16, code: u16, value: i32) -> [u8; INPUT_EVENT_SIZE] {
    let ev = libc::input_event {
        time: libc::timeval { tv_sec: at.as_secs() as libc::time_t, tv_usec: at.subsec_micros() as libc::suseconds_t },
        type_,
        code,
        value,
    };
    let mut out = [0u8; INPUT_EVENT_SIZE];
    // SAFETY: input_event is plain old data of exactly INPUT_EVENT_SIZE bytes.
    unsafe { std::ptr::copy_nonoverlapping(&ev as *const _ as *const u8, out.as_mut_ptr(), INPUT_EVENT_SIZE) };
    out
}

fn decode_input_event(b: &[u8; INPUT_EVENT_SIZE]) -> libc::input_event {
    // SAFETY: every bit pattern is a valid input_event; read_unaligned copes with the byte array.
    unsafe { std::ptr::read_unaligned(b.as_ptr() as *const libc::input_event) }
}

/// A key of a Linux input device, read as raw `struct input_event`s.
pub struct EvdevButton {
    file: File,
    name: String,
    talk_code: u16,
    stop_code: Option<u16>,
}

impl EvdevButton {
    /// Opens /dev/input/eventN, asks for CLOCK_MONOTONIC timestamps, and grabs the
    /// device when `grab` (so the pedal's key does not also type into a console).
    pub fn open(path: &Path, talk_code: u32, stop_code: Option<u32>, grab: bool) -> Result<Self, CommandError> {
        let name = path.display().to_string();
        let err = |what: &str, reason: String| CommandError::Button { device: name.clone(), what: what.into(), reason };
        let file = File::open(path).map_err(|e| err("open", format!("{e} (is the daemon in the input group?)")))?;
        let fd = file.as_raw_fd();
        let clock: libc::c_int = libc::CLOCK_MONOTONIC;
        // SAFETY: ioctl with a pointer to an int, as EVIOCSCLOCKID expects.
        if unsafe { libc::ioctl(fd, EVIOCSCLOCKID, &clock) } != 0 {
            return Err(err("EVIOCSCLOCKID", format!("{} (not an evdev device?)", std::io::Error::last_os_error())));
        }
        if grab {
            // SAFETY: EVIOCGRAB takes an int by value.
            if unsafe { libc::ioctl(fd, EVIOCGRAB, 1 as libc::c_int) } != 0 {
                return Err(err(
                    "EVIOCGRAB",
                    format!("{} (another program holds it?)", std::io::Error::last_os_error()),
                ));
            }
        }
        let code = |c: u32| u16::try_from(c).map_err(|_| err("key code", format!("{c} does not fit an evdev code")));
        Ok(EvdevButton { file, talk_code: code(talk_code)?, stop_code: stop_code.map(code).transpose()?, name })
    }

    /// Reads events from any file already open (a pipe in tests). Timestamps must
    /// be on CLOCK_MONOTONIC.
    pub fn from_file(file: File, name: &str, talk_code: u16, stop_code: Option<u16>) -> Self {
        EvdevButton { file, name: name.into(), talk_code, stop_code }
    }

    fn read_event(&mut self) -> Result<libc::input_event, CommandError> {
        let mut b = [0u8; INPUT_EVENT_SIZE];
        self.file.read_exact(&mut b).map_err(|e| CommandError::Button {
            device: self.name.clone(),
            what: "read".into(),
            reason: if e.kind() == std::io::ErrorKind::UnexpectedEof {
                "device closed".into()
            } else {
                format!("{e} (unplugged?)")
            },
        })?;
        Ok(decode_input_event(&b))
    }
}

fn wait_readable(fd: RawFd, timeout: Duration) -> bool {
    let mut p = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
    let ms = timeout.as_millis().min(i32::MAX as u128) as libc::c_int;
    // SAFETY: one valid pollfd.
    unsafe { libc::poll(&mut p, 1, ms) > 0 }
}

impl ButtonSource for EvdevButton {
    fn next_edge(&mut self, timeout: Duration) -> Result<Option<Edge>, CommandError> {
        let deadline = monotonic_now() + timeout;
        loop {
            let left = deadline.saturating_sub(monotonic_now());
            if !wait_readable(self.file.as_raw_fd(), left) {
                return Ok(None);
            }
            let ev = self.read_event()?;
            // value 2 is autorepeat while held: not an edge.
            if ev.type_ != EV_KEY || ev.value == 2 {
                continue;
            }
            let key = if ev.code == self.talk_code {
                Key::Talk
            } else if Some(ev.code) == self.stop_code {
                Key::Stop
            } else {
                continue;
            };
            let at = Duration::new(ev.time.tv_sec as u64, (ev.time.tv_usec as u32).saturating_mul(1000));
            return Ok(Some(Edge { at, key, pressed: ev.value == 1 }));
        }
    }

    fn now(&self) -> Duration {
        monotonic_now()
    }

    fn describe(&self) -> String {
        format!("evdev {} (talk key {}, stop key {:?})", self.name, self.talk_code, self.stop_code)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(m: u64) -> Duration {
        Duration::from_millis(m)
    }

    #[test]
    fn input_event_layout_matches_the_kernel() {
        assert_eq!(INPUT_EVENT_SIZE, if cfg!(target_pointer_width = "64") { 24 } else { 16 });
        let b = encode_input_event(Duration::new(5, 250_000_000), EV_KEY, 183, 1);
        if cfg!(all(target_pointer_width = "64", target_endian = "little")) {
            assert_eq!(&b[0..8], &5u64.to_le_bytes());
            assert_eq!(&b[8..16], &250_000u64.to_le_bytes());
            assert_eq!(&b[16..18], &1u16.to_le_bytes());
            assert_eq!(&b[18..20], &183u16.to_le_bytes());
            assert_eq!(&b[20..24], &1i32.to_le_bytes());
        }
    }

    #[test]
    fn evdev_reader_decodes_events_from_a_pipe() {
        let mut fds = [0; 2];
        // SAFETY: valid array for two fds.
        assert_eq!(unsafe { libc::pipe(fds.as_mut_ptr()) }, 0);
        use std::os::unix::io::FromRawFd;
        // SAFETY: fresh fds we own.
        let (r, mut w) = unsafe { (File::from_raw_fd(fds[0]), File::from_raw_fd(fds[1])) };
        let mut btn = EvdevButton::from_file(r, "pipe", 183, Some(184));
        // evdev stamps carry microseconds.
        let t0 = Duration::from_micros(monotonic_now().as_micros() as u64);
        use std::io::Write;
        let mut bytes = Vec::new();
        for (dt, type_, code, value) in [
            (0u64, EV_KEY, 30u16, 1i32), // another key: ignored
            (1, 0x04, 4, 458856),        // EV_MSC scan code: ignored
            (2, EV_KEY, 183, 1),
            (3, 0, 0, 0),          // EV_SYN
            (500, EV_KEY, 183, 2), // autorepeat: ignored
            (900, EV_KEY, 183, 0),
            (950, EV_KEY, 184, 1),
        ] {
            bytes.extend(encode_input_event(t0 + ms(dt), type_, code, value));
        }
        w.write_all(&bytes).unwrap();
        let mut got = Vec::new();
        while let Some(e) = btn.next_edge(ms(50)).unwrap() {
            got.push(((e.at - t0).as_millis() as u64, e.key, e.pressed));
        }
        assert_eq!(got, vec![(2, Key::Talk, true), (900, Key::Talk, false), (950, Key::Stop, true)]);
        // A truncated event and then EOF is an error, not a hang or a panic.
        w.write_all(&bytes[..10]).unwrap();
        drop(w);
        let e = btn.next_edge(ms(50)).unwrap_err().to_string();
        assert!(e.contains("device closed"), "{e}");
    }

    #[test]
    fn evdev_open_rejects_a_non_input_file() {
        let f = tempfile::NamedTempFile::new().unwrap();
        let e = EvdevButton::open(f.path(), 183, None, false).err().unwrap().to_string();
        assert!(e.contains("EVIOCSCLOCKID"), "{e}");
        let e = EvdevButton::open(Path::new("/dev/input/does-not-exist"), 183, None, false).err().unwrap().to_string();
        assert!(e.contains("open"), "{e}");
    }
}
