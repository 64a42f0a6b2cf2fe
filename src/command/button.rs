//! Push-to-talk buttons: raw edges from a device, a debouncer, and the
//! press/hold/release state machine.
//!
//! The layers are separate so the logic can be tested without hardware:
//! [`ButtonSource`] (evdev key, GPIO line, or [`FakeButton`]) yields raw [`Edge`]s
//! stamped on CLOCK_MONOTONIC; [`Debouncer`] turns a bouncing contact into clean
//! [`ButtonEvent`]s; [`PushToTalk`] turns those into [`PttAction`]s (start recording,
//! finish, cancel, stop).
use super::settings::{ButtonKind, ButtonSettings};
use super::CommandError;
use std::fs::File;
use std::io::Read;
use std::os::unix::io::{AsRawFd, RawFd};
use std::path::Path;
use std::time::Duration;

/// Which button.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Key {
    /// Push-to-talk.
    Talk,
    /// Stop the arm.
    Stop,
}

/// A raw contact change, as the device reported it (may bounce).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Edge {
    /// CLOCK_MONOTONIC time of the change.
    pub at: Duration,
    pub key: Key,
    pub pressed: bool,
}

/// A debounced press or release.
pub type ButtonEvent = Edge;

/// A source of raw button edges.
pub trait ButtonSource: Send {
    /// The next edge, or `None` if none came within `timeout`.
    fn next_edge(&mut self, timeout: Duration) -> Result<Option<Edge>, CommandError>;
    /// The current time on the clock the edges are stamped with.
    fn now(&self) -> Duration;
    /// Human-readable name for logs.
    fn describe(&self) -> String;
}

use crate::clock::monotonic_now;

/// Opens the configured button, or `None` for `kind = "none"`.
pub fn open(settings: &ButtonSettings) -> Result<Option<Box<dyn ButtonSource>>, CommandError> {
    Ok(match settings.kind {
        ButtonKind::None => None,
        ButtonKind::Evdev => Some(Box::new(EvdevButton::open(
            &settings.device,
            settings.key_code,
            settings.stop_key_code,
            settings.grab,
        )?)),
        ButtonKind::Gpio => Some(Box::new(GpioButton::open(
            &settings.device,
            settings.key_code,
            settings.stop_key_code,
            settings.active_low,
        )?)),
    })
}

// ---------------------------------------------------------------- evdev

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

// ---------------------------------------------------------------- GPIO

/// A button on a GPIO line through the GPIO character device (uAPI v2).
pub struct GpioButton {
    request: gpiocdev::Request,
    name: String,
    talk: u32,
    stop: Option<u32>,
}

impl GpioButton {
    /// Requests the line(s) as inputs with both-edge detection. `active_low`: the
    /// button pulls the line to ground, so the internal pull-up is enabled.
    pub fn open(chip: &Path, talk: u32, stop: Option<u32>, active_low: bool) -> Result<Self, CommandError> {
        let mut lines = vec![talk];
        lines.extend(stop);
        let mut b = gpiocdev::Request::builder();
        b.on_chip(chip)
            .with_consumer("graspd-ptt")
            .with_lines(&lines)
            .as_input()
            .with_edge_detection(gpiocdev::line::EdgeDetection::BothEdges)
            .with_event_clock(gpiocdev::line::EventClock::Monotonic);
        if active_low {
            b.as_active_low().with_bias(gpiocdev::line::Bias::PullUp);
        }
        let request = b.request().map_err(|e| CommandError::Button {
            device: chip.display().to_string(),
            what: format!("request lines {lines:?}"),
            reason: e.to_string(),
        })?;
        Ok(GpioButton { request, name: chip.display().to_string(), talk, stop })
    }
}

impl ButtonSource for GpioButton {
    fn next_edge(&mut self, timeout: Duration) -> Result<Option<Edge>, CommandError> {
        let err = |what: &str, e: gpiocdev::Error| CommandError::Button {
            device: self.name.clone(),
            what: what.into(),
            reason: e.to_string(),
        };
        if !self.request.wait_edge_event(timeout).map_err(|e| err("wait", e))? {
            return Ok(None);
        }
        let ev = self.request.read_edge_event().map_err(|e| err("read", e))?;
        let key = if ev.offset == self.talk {
            Key::Talk
        } else if Some(ev.offset) == self.stop {
            Key::Stop
        } else {
            return Ok(None);
        };
        Ok(Some(Edge {
            at: Duration::from_nanos(ev.timestamp_ns),
            key,
            pressed: ev.kind == gpiocdev::line::EdgeKind::Rising,
        }))
    }

    fn now(&self) -> Duration {
        monotonic_now()
    }

    fn describe(&self) -> String {
        format!("gpio {} (talk line {}, stop line {:?})", self.name, self.talk, self.stop)
    }
}

// ---------------------------------------------------------------- fake

/// Replays a script of edges in virtual time: `next_edge` jumps the clock to the
/// next edge if it falls within the timeout, else by the timeout. After the script
/// (plus `tail`), it reports the device closed.
pub struct FakeButton {
    script: std::collections::VecDeque<Edge>,
    now: Duration,
    end: Duration,
}

impl FakeButton {
    /// `edges` as (milliseconds, key, pressed); they must be in time order.
    pub fn new(edges: &[(u64, Key, bool)], tail: Duration) -> Self {
        let script: std::collections::VecDeque<Edge> =
            edges.iter().map(|&(ms, key, pressed)| Edge { at: Duration::from_millis(ms), key, pressed }).collect();
        let end = script.back().map(|e| e.at).unwrap_or_default() + tail;
        FakeButton { script, now: Duration::ZERO, end }
    }
}

impl ButtonSource for FakeButton {
    fn next_edge(&mut self, timeout: Duration) -> Result<Option<Edge>, CommandError> {
        if let Some(e) = self.script.front() {
            if e.at <= self.now + timeout {
                self.now = self.now.max(e.at);
                return Ok(self.script.pop_front());
            }
        }
        if self.script.is_empty() && self.now >= self.end {
            return Err(CommandError::Button {
                device: "fake".into(),
                what: "read".into(),
                reason: "device closed".into(),
            });
        }
        self.now += timeout;
        Ok(None)
    }

    fn now(&self) -> Duration {
        self.now
    }

    fn describe(&self) -> String {
        "fake button".into()
    }
}

// ---------------------------------------------------------------- debouncing

#[derive(Debug, Clone, Copy, Default)]
struct LineState {
    stable: bool,
    raw: bool,
    last_change: Duration,
}

/// Accepts a change only after the contact has stayed in the new state for the
/// debounce period, so bounces (of either polarity) never reach the state machine.
/// Event times are the time of the change that settled, not of the settling.
#[derive(Debug, Clone)]
pub struct Debouncer {
    period: Duration,
    talk: LineState,
    stop: LineState,
}

impl Debouncer {
    pub fn new(period: Duration) -> Self {
        Debouncer { period, talk: LineState::default(), stop: LineState::default() }
    }

    fn line(&mut self, key: Key) -> &mut LineState {
        match key {
            Key::Talk => &mut self.talk,
            Key::Stop => &mut self.stop,
        }
    }

    /// Feeds a raw edge; returns the events that settled up to its time.
    pub fn feed(&mut self, edge: Edge) -> Vec<ButtonEvent> {
        let mut out = self.settle(edge.at);
        let line = self.line(edge.key);
        if edge.pressed != line.raw {
            line.raw = edge.pressed;
            line.last_change = edge.at;
        }
        out.extend(self.settle(edge.at));
        out
    }

    /// Emits changes that have been stable for the period by `now`.
    pub fn settle(&mut self, now: Duration) -> Vec<ButtonEvent> {
        let mut out = Vec::new();
        for key in [Key::Talk, Key::Stop] {
            let period = self.period;
            let l = self.line(key);
            if l.raw != l.stable && now.saturating_sub(l.last_change) >= period {
                l.stable = l.raw;
                out.push(Edge { at: l.last_change, key, pressed: l.raw });
            }
        }
        out.sort_by_key(|e| e.at);
        out
    }

    /// When a pending change will settle, if one is pending.
    pub fn next_deadline(&self) -> Option<Duration> {
        [self.talk, self.stop].iter().filter(|l| l.raw != l.stable).map(|l| l.last_change + self.period).min()
    }
}

// ---------------------------------------------------------------- push-to-talk

/// What the push-to-talk logic asks its driver to do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PttAction {
    /// Talk pressed: start capturing audio.
    StartRecording,
    /// Talk released (or held to the recording limit): stop, transcribe, run.
    FinishRecording { held: Duration },
    /// Drop the recording (press too short, or a stop came in).
    CancelRecording,
    /// Stop the arm now.
    Stop,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PttState {
    Idle,
    Recording {
        since: Duration,
    },
    /// Recording finished or cancelled while the key is still down: wait for release.
    WaitRelease,
}

/// The press/hold/release state machine, fed debounced events and the time.
#[derive(Debug, Clone)]
pub struct PushToTalk {
    state: PttState,
    min_press: Duration,
    long_press: Option<Duration>,
    max_record: Duration,
}

impl PushToTalk {
    pub fn new(settings: &ButtonSettings) -> Self {
        PushToTalk {
            state: PttState::Idle,
            min_press: Duration::from_millis(settings.min_press_ms),
            long_press: (settings.long_press_ms > 0).then(|| Duration::from_millis(settings.long_press_ms)),
            max_record: Duration::from_millis(settings.max_record_ms),
        }
    }

    pub fn is_recording(&self) -> bool {
        matches!(self.state, PttState::Recording { .. })
    }

    /// Handles one debounced event.
    pub fn on_event(&mut self, ev: ButtonEvent) -> Vec<PttAction> {
        use PttAction::*;
        match (ev.key, ev.pressed, self.state) {
            (Key::Stop, true, PttState::Recording { .. }) => {
                self.state = PttState::WaitRelease;
                vec![CancelRecording, Stop]
            }
            (Key::Stop, true, _) => vec![Stop],
            (Key::Stop, false, _) => vec![],
            (Key::Talk, true, PttState::Idle) => {
                self.state = PttState::Recording { since: ev.at };
                vec![StartRecording]
            }
            (Key::Talk, true, _) => vec![],
            (Key::Talk, false, PttState::Recording { since }) => {
                self.state = PttState::Idle;
                let held = ev.at.saturating_sub(since);
                if held < self.min_press {
                    vec![CancelRecording]
                } else {
                    vec![FinishRecording { held }]
                }
            }
            (Key::Talk, false, _) => {
                self.state = PttState::Idle;
                vec![]
            }
        }
    }

    /// Handles time passing: long press (stop) and the recording limit.
    pub fn tick(&mut self, now: Duration) -> Vec<PttAction> {
        let PttState::Recording { since } = self.state else {
            return vec![];
        };
        let held = now.saturating_sub(since);
        if let Some(long) = self.long_press {
            if held >= long && long <= self.max_record {
                self.state = PttState::WaitRelease;
                return vec![PttAction::CancelRecording, PttAction::Stop];
            }
        }
        if held >= self.max_record {
            self.state = PttState::WaitRelease;
            return vec![PttAction::FinishRecording { held }];
        }
        vec![]
    }

    /// When `tick` next has something to do.
    pub fn next_deadline(&self) -> Option<Duration> {
        let PttState::Recording { since } = self.state else {
            return None;
        };
        let limit = self.long_press.map_or(self.max_record, |l| l.min(self.max_record));
        Some(since + limit)
    }
}

/// Runs a source through debouncer and state machine until the source ends,
/// collecting (time, action). The push-to-talk driver does the same with actions
/// executed; this form is for tests and `graspd doctor`-style checks.
pub fn drive(
    source: &mut dyn ButtonSource,
    settings: &ButtonSettings,
    max_wait: Duration,
) -> (Vec<(Duration, PttAction)>, CommandError) {
    let mut deb = Debouncer::new(Duration::from_millis(settings.debounce_ms));
    let mut ptt = PushToTalk::new(settings);
    let mut out = Vec::new();
    loop {
        match step(source, &mut deb, &mut ptt, max_wait) {
            Ok(actions) => out.extend(actions),
            Err(e) => return (out, e),
        }
    }
}

/// One round: wait for an edge or the next deadline, then return due actions with
/// the time they happened.
pub fn step(
    source: &mut dyn ButtonSource,
    deb: &mut Debouncer,
    ptt: &mut PushToTalk,
    max_wait: Duration,
) -> Result<Vec<(Duration, PttAction)>, CommandError> {
    let now = source.now();
    let deadline = [deb.next_deadline(), ptt.next_deadline()].into_iter().flatten().min();
    let timeout = deadline.map_or(max_wait, |d| d.saturating_sub(now).min(max_wait));
    let mut out = Vec::new();
    let mut events = match source.next_edge(timeout)? {
        Some(edge) => deb.feed(edge),
        None => Vec::new(),
    };
    let now = source.now();
    events.extend(deb.settle(now));
    for ev in events {
        // A deadline that passed before this event (e.g. the recording limit) fires first.
        out.extend(ptt.tick(ev.at).into_iter().map(|a| (ev.at, a)));
        out.extend(ptt.on_event(ev).into_iter().map(|a| (ev.at, a)));
    }
    out.extend(ptt.tick(now).into_iter().map(|a| (now, a)));
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use PttAction::*;

    fn ms(m: u64) -> Duration {
        Duration::from_millis(m)
    }

    fn settings() -> ButtonSettings {
        ButtonSettings {
            debounce_ms: 20,
            min_press_ms: 150,
            long_press_ms: 0,
            max_record_ms: 5000,
            ..Default::default()
        }
    }

    fn run(edges: &[(u64, Key, bool)], s: &ButtonSettings) -> Vec<(u64, PttAction)> {
        let mut src = FakeButton::new(edges, ms(10_000));
        let (actions, end) = drive(&mut src, s, ms(100));
        assert!(end.to_string().contains("device closed"), "{end}");
        actions.into_iter().map(|(t, a)| (t.as_millis() as u64, a)).collect()
    }

    #[test]
    fn debouncer_swallows_bounces_on_press_and_release() {
        let mut d = Debouncer::new(ms(20));
        let mut out = Vec::new();
        // Press bounces for 6 ms, release bounces for 9 ms.
        for (t, p) in [
            (100, true),
            (102, false),
            (103, true),
            (106, false),
            (106, true),
            (900, false),
            (903, true),
            (905, false),
            (909, true),
            (909, false),
        ] {
            out.extend(d.feed(Edge { at: ms(t), key: Key::Talk, pressed: p }));
        }
        out.extend(d.settle(ms(2000)));
        let got: Vec<(u64, bool)> = out.iter().map(|e| (e.at.as_millis() as u64, e.pressed)).collect();
        assert_eq!(got, vec![(106, true), (909, false)]);
        assert_eq!(d.next_deadline(), None);
    }

    #[test]
    fn debouncer_ignores_glitches_shorter_than_the_period() {
        let mut d = Debouncer::new(ms(20));
        let mut out = d.feed(Edge { at: ms(50), key: Key::Talk, pressed: true });
        out.extend(d.feed(Edge { at: ms(65), key: Key::Talk, pressed: false })); // 15 ms spike
        assert_eq!(d.next_deadline(), None, "back at the stable state: nothing pending");
        out.extend(d.settle(ms(500)));
        assert!(out.is_empty(), "{out:?}");
        // Zero period passes every change straight through.
        let mut d = Debouncer::new(Duration::ZERO);
        assert_eq!(d.feed(Edge { at: ms(1), key: Key::Stop, pressed: true }).len(), 1);
    }

    #[test]
    fn press_talk_release_with_bounces() {
        let edges = [
            (1000, Key::Talk, true),
            (1003, Key::Talk, false),
            (1005, Key::Talk, true),
            (2500, Key::Talk, false),
            (2502, Key::Talk, true),
            (2507, Key::Talk, false),
        ];
        assert_eq!(run(&edges, &settings()), vec![(1005, StartRecording), (2507, FinishRecording { held: ms(1502) })]);
    }

    #[test]
    fn short_press_is_cancelled_and_stop_key_stops() {
        let edges = [
            (100, Key::Talk, true),
            (200, Key::Talk, false), // 100 ms < 150 ms
            (1000, Key::Talk, true),
            (1500, Key::Stop, true),
            (1502, Key::Stop, false),
            (1504, Key::Stop, true),
            (1700, Key::Stop, false),
            (2000, Key::Talk, false),
            (3000, Key::Stop, true),
            (3100, Key::Stop, false),
        ];
        assert_eq!(
            run(&edges, &settings()),
            vec![
                (100, StartRecording),
                (200, CancelRecording),
                (1000, StartRecording),
                (1504, CancelRecording),
                (1504, Stop),
                (3000, Stop)
            ]
        );
    }

    #[test]
    fn long_press_means_stop_and_recording_is_capped() {
        let s = ButtonSettings { long_press_ms: 2000, ..settings() };
        assert_eq!(
            run(&[(0, Key::Talk, true), (3000, Key::Talk, false)], &s),
            vec![(0, StartRecording), (2000, CancelRecording), (2000, Stop)]
        );
        let s = ButtonSettings { max_record_ms: 1000, ..settings() };
        assert_eq!(
            run(
                &[(0, Key::Talk, true), (4000, Key::Talk, false), (5000, Key::Talk, true), (5400, Key::Talk, false)],
                &s
            ),
            vec![
                (0, StartRecording),
                (1000, FinishRecording { held: ms(1000) }),
                (5000, StartRecording),
                (5400, FinishRecording { held: ms(400) })
            ]
        );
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

    #[test]
    fn gpio_open_reports_a_missing_chip() {
        let e = GpioButton::open(Path::new("/dev/gpiochip-none"), 4, None, true).err().unwrap().to_string();
        assert!(e.contains("/dev/gpiochip-none"), "{e}");
    }
}
