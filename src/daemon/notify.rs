//! The sd_notify protocol, written out: one datagram per message to the Unix
//! socket systemd names in `NOTIFY_SOCKET` (a path, or `@name` for Linux's
//! abstract namespace), each message `KEY=value` lines. `WATCHDOG_USEC` (with
//! `WATCHDOG_PID`, when set, naming this process) says how often systemd wants
//! `WATCHDOG=1`. Without `NOTIFY_SOCKET` (not under systemd) every call is a no-op.
//!
//! A failed send is logged, never fatal: the daemon's work does not depend on
//! systemd listening.

use std::ffi::OsStr;
use std::os::linux::net::SocketAddrExt;
use std::os::unix::ffi::OsStrExt;
use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::time::Duration;

/// How long a send may wait for room in systemd's queue before the message is dropped.
const SEND_TIMEOUT: Duration = Duration::from_millis(500);

#[derive(Debug, thiserror::Error)]
pub enum NotifyError {
    #[error("NOTIFY_SOCKET={0:?}: not an absolute path or an @abstract name")]
    BadAddress(String),
    #[error("WATCHDOG_USEC={0:?}: not a positive number of microseconds")]
    BadWatchdog(String),
    #[error("NOTIFY_SOCKET {addr}: {source}")]
    Socket { addr: String, source: std::io::Error },
}

/// Where to tell systemd about this process's state (or nowhere).
pub struct Notifier {
    link: Option<(UnixDatagram, SocketAddr, String)>,
    watchdog: Option<Duration>,
}

impl Notifier {
    /// No socket: every message is dropped.
    pub fn disabled() -> Notifier {
        Notifier { link: None, watchdog: None }
    }

    /// From the environment systemd gives a `Type=notify` service.
    pub fn from_env() -> Result<Notifier, NotifyError> {
        let var = |k: &str| std::env::var_os(k);
        Notifier::from_vars(
            var("NOTIFY_SOCKET").as_deref(),
            var("WATCHDOG_USEC").as_deref(),
            var("WATCHDOG_PID").as_deref(),
        )
    }

    /// As [`Notifier::from_env`], from given values (tests, and the pure part of it).
    pub fn from_vars(
        socket: Option<&OsStr>,
        usec: Option<&OsStr>,
        pid: Option<&OsStr>,
    ) -> Result<Notifier, NotifyError> {
        let Some(socket) = socket.filter(|s| !s.is_empty()) else {
            return Ok(Notifier::disabled());
        };
        // WATCHDOG_PID names the process the watchdog is for; a child that inherited
        // the variables must not ping on its parent's behalf.
        let for_us = pid.is_none_or(|p| p.as_bytes() == std::process::id().to_string().as_bytes());
        let watchdog = match usec {
            Some(u) if for_us => {
                let text = u.to_string_lossy();
                match text.parse::<u64>() {
                    Ok(n) if n > 0 => Some(Duration::from_micros(n)),
                    _ => return Err(NotifyError::BadWatchdog(text.into_owned())),
                }
            }
            _ => None,
        };
        let mut n = Notifier::to_socket(socket)?;
        n.watchdog = watchdog;
        Ok(n)
    }

    /// A notifier for the socket at `addr` (`/path` or `@abstract`), no watchdog.
    pub fn to_socket(addr: &OsStr) -> Result<Notifier, NotifyError> {
        let shown = addr.to_string_lossy().into_owned();
        let bytes = addr.as_bytes();
        let sock_err = |source| NotifyError::Socket { addr: shown.clone(), source };
        let target = match bytes.first() {
            Some(b'@') => SocketAddr::from_abstract_name(&bytes[1..]).map_err(sock_err)?,
            Some(b'/') => SocketAddr::from_pathname(std::path::Path::new(addr)).map_err(sock_err)?,
            _ => return Err(NotifyError::BadAddress(shown)),
        };
        let sock = UnixDatagram::unbound().map_err(sock_err)?;
        // Blocking, as libsystemd sends, so a busy systemd does not lose READY=1; but
        // bounded, since worker threads send state lines and must not stall for long.
        sock.set_write_timeout(Some(SEND_TIMEOUT)).map_err(sock_err)?;
        Ok(Notifier { link: Some((sock, target, shown)), watchdog: None })
    }

    /// Sets how often systemd expects a ping (tests; in service, `WATCHDOG_USEC`).
    pub fn with_watchdog(mut self, every: Duration) -> Notifier {
        self.watchdog = Some(every);
        self
    }

    pub fn is_enabled(&self) -> bool {
        self.link.is_some()
    }

    /// systemd's watchdog timeout, when it has one for this process.
    pub fn watchdog_timeout(&self) -> Option<Duration> {
        self.link.as_ref().and(self.watchdog)
    }

    /// Sends one message (newline-separated `KEY=value` assignments).
    pub fn send(&self, message: &str) -> Result<(), NotifyError> {
        let Some((sock, target, shown)) = &self.link else { return Ok(()) };
        sock.send_to_addr(message.as_bytes(), target)
            .map(|_| ())
            .map_err(|source| NotifyError::Socket { addr: shown.clone(), source })
    }

    fn send_logged(&self, message: &str) {
        if let Err(e) = self.send(message) {
            log::warn!("sd_notify: {e}");
        }
    }

    /// `READY=1`, with the state line that goes with it.
    pub fn ready(&self, status: &str) {
        self.send_logged(&format!("READY=1\nSTATUS={}", one_line(status)));
    }

    /// `STATUS=`: what `systemctl status` shows.
    pub fn status(&self, status: &str) {
        self.send_logged(&format!("STATUS={}", one_line(status)));
    }

    /// `WATCHDOG=1`: the caller has just checked that the daemon works.
    pub fn watchdog(&self) {
        self.send_logged("WATCHDOG=1");
    }

    /// `STOPPING=1` and the state line.
    pub fn stopping(&self, status: &str) {
        self.send_logged(&format!("STOPPING=1\nSTATUS={}", one_line(status)));
    }
}

/// A newline would start a new assignment: status text stays on its line.
fn one_line(s: &str) -> String {
    s.replace(['\n', '\r'], " ")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn os(s: &str) -> &OsStr {
        OsStr::new(s)
    }

    fn recv(sock: &UnixDatagram) -> String {
        sock.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        let mut buf = [0u8; 512];
        let n = sock.recv(&mut buf).unwrap();
        String::from_utf8(buf[..n].to_vec()).unwrap()
    }

    #[test]
    fn without_notify_socket_nothing_is_sent() {
        let n = Notifier::from_vars(None, Some(os("30000000")), None).unwrap();
        assert!(!n.is_enabled() && n.watchdog_timeout().is_none());
        n.send("READY=1").unwrap();
    }

    #[test]
    fn messages_reach_a_path_socket() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("notify");
        let sock = UnixDatagram::bind(&path).unwrap();
        let n = Notifier::from_vars(Some(path.as_os_str()), Some(os("500000")), None).unwrap();
        assert_eq!(n.watchdog_timeout(), Some(Duration::from_millis(500)));
        n.ready("ready\nREADY=0");
        assert_eq!(recv(&sock), "READY=1\nSTATUS=ready READY=0");
        n.watchdog();
        assert_eq!(recv(&sock), "WATCHDOG=1");
    }

    #[test]
    fn messages_reach_an_abstract_socket() {
        let name = format!("graspd-notify-test-{}", std::process::id());
        let sock = UnixDatagram::bind_addr(&SocketAddr::from_abstract_name(name.as_bytes()).unwrap()).unwrap();
        let n = Notifier::from_vars(Some(os(&format!("@{name}"))), None, None).unwrap();
        n.stopping("stopping");
        assert_eq!(recv(&sock), "STOPPING=1\nSTATUS=stopping");
    }

    #[test]
    fn watchdog_is_only_for_the_named_pid() {
        let other = (std::process::id() + 1).to_string();
        let n = Notifier::from_vars(Some(os("@x")), Some(os("1000")), Some(os(&other))).unwrap();
        assert_eq!(n.watchdog_timeout(), None);
        let me = std::process::id().to_string();
        let n = Notifier::from_vars(Some(os("@x")), Some(os("1000")), Some(os(&me))).unwrap();
        assert_eq!(n.watchdog_timeout(), Some(Duration::from_millis(1)));
    }

    #[test]
    fn bad_values_are_refused_by_name() {
        let e = Notifier::from_vars(Some(os("relative/sock")), None, None).err().unwrap();
        assert!(e.to_string().contains("NOTIFY_SOCKET=\"relative/sock\""), "{e}");
        let e = Notifier::from_vars(Some(os("@x")), Some(os("soon")), None).err().unwrap();
        assert!(e.to_string().contains("WATCHDOG_USEC=\"soon\""), "{e}");
        // A send to a socket nobody bound fails with the address in the message.
        let n = Notifier::to_socket(os("/nonexistent/graspd-notify")).unwrap();
        assert!(n.send("READY=1").unwrap_err().to_string().contains("/nonexistent/graspd-notify"));
    }
}
