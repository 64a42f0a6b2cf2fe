//! The control socket server and its client.
//!
//! A Unix-domain socket (mode and group from the settings, so only the operator
//! group can command the arm) and, only when configured, a TCP listener whose
//! requests must carry a token. One thread accepts per listener, one thread serves
//! each connection; a malformed line gets an error reply and the connection stays up.
//!
//! Nobody can lock the others out, and nothing can lock out stop: connections are
//! capped in all and per peer (uid on the Unix socket, address over TCP), an idle
//! connection is closed after [`Limits::idle_timeout`], a request line must be
//! finished within [`Limits::line_timeout`] of its first byte, and stop has its own
//! datagram socket ([`super::stop_socket`]) that takes no connection at all.
use super::protocol::{CommandHandler, Origin, Request, Response, WireRequest};
use super::settings::CommandSettings;
use super::utterance::UtteranceParser;
use super::CommandError;
use std::collections::HashMap;
use std::ffi::CString;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::os::unix::fs::{FileTypeExt, PermissionsExt};
use std::os::unix::io::{AsRawFd, RawFd};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

pub use super::client::{grasp_cli, send, send_tcp};

/// Longest request line accepted; a client sending more is cut off.
pub const MAX_LINE: usize = 64 * 1024;
/// Connections served at once; more are answered with an error and closed.
pub const MAX_CONNECTIONS: usize = 32;
/// Connections one peer (a uid, or a TCP address) may hold at once.
pub const MAX_PER_PEER: usize = 8;

/// What one client may hold, and for how long.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    pub max_connections: usize,
    pub max_per_peer: usize,
    /// A connection with no request in progress is closed after this long
    /// (a `wait` that is being answered is not idle).
    pub idle_timeout: Duration,
    /// A request line must be complete this long after its first byte (slow clients).
    pub line_timeout: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_connections: MAX_CONNECTIONS,
            max_per_peer: MAX_PER_PEER,
            idle_timeout: Duration::from_secs(60),
            line_timeout: Duration::from_secs(10),
        }
    }
}
/// How often blocked threads look at the shutdown flag.
const POLL_INTERVAL: Duration = Duration::from_millis(200);

/// What the server needs, taken from [`CommandSettings`].
#[derive(Debug, Clone)]
pub struct ServerConfig {
    pub socket_path: PathBuf,
    pub socket_group: Option<String>,
    pub socket_mode: u32,
    /// TCP address and the token every TCP request must carry.
    pub tcp: Option<(SocketAddr, String)>,
    pub limits: Limits,
}

impl ServerConfig {
    /// The Unix socket alone, owner-only (0600), default limits: a server for tests and
    /// benchmarks of the command path.
    pub fn unix_only(socket_path: PathBuf) -> Self {
        ServerConfig { socket_path, socket_group: None, socket_mode: 0o600, tcp: None, limits: Limits::default() }
    }

    /// From the settings, reading the token file when TCP is on.
    pub fn from_settings(s: &CommandSettings) -> Result<Self, CommandError> {
        let tcp = match (&s.tcp_listen, &s.tcp_token_file) {
            (Some(addr), Some(file)) => {
                let addr: SocketAddr = addr
                    .parse()
                    .map_err(|_| CommandError::BadRequest(format!("tcp_listen {addr:?} is not address:port")))?;
                Some((addr, read_token(file)?))
            }
            (Some(_), None) => {
                return Err(CommandError::Token {
                    path: PathBuf::new(),
                    reason: "tcp_listen is set without tcp_token_file".into(),
                })
            }
            _ => None,
        };
        Ok(ServerConfig {
            socket_path: s.socket_path.clone(),
            socket_group: s.socket_group.clone(),
            socket_mode: s.socket_mode,
            tcp,
            limits: Limits::default(),
        })
    }
}

/// Reads the TCP token: the file's first line, at least 16 characters.
pub fn read_token(path: &Path) -> Result<String, CommandError> {
    let text =
        std::fs::read_to_string(path).map_err(|e| CommandError::Token { path: path.into(), reason: e.to_string() })?;
    let token = text.lines().next().unwrap_or("").trim().to_string();
    if token.len() < 16 {
        return Err(CommandError::Token {
            path: path.into(),
            reason: format!("the token is {} characters; use at least 16", token.len()),
        });
    }
    Ok(token)
}

/// Looks a group up by name (getgrnam_r).
pub fn group_id(name: &str) -> Result<libc::gid_t, CommandError> {
    let cname = CString::new(name).map_err(|_| CommandError::NoSuchGroup(name.into()))?;
    let mut buf = vec![0 as libc::c_char; 1024];
    loop {
        let mut grp: libc::group = unsafe { std::mem::zeroed() };
        let mut result: *mut libc::group = std::ptr::null_mut();
        // SAFETY: all pointers are valid for the call; buf outlives it.
        let rc = unsafe { libc::getgrnam_r(cname.as_ptr(), &mut grp, buf.as_mut_ptr(), buf.len(), &mut result) };
        if rc == libc::ERANGE && buf.len() < 1 << 20 {
            buf.resize(buf.len() * 2, 0);
            continue;
        }
        if rc != 0 || result.is_null() {
            return Err(CommandError::NoSuchGroup(name.into()));
        }
        return Ok(grp.gr_gid);
    }
}

/// The running control server. Dropping it (or [`ControlServer::shutdown`]) stops
/// accepting, ends the connection threads within [`POLL_INTERVAL`] of their next
/// idle moment, and removes the socket file.
pub struct ControlServer {
    shutdown: Arc<AtomicBool>,
    accept_threads: Vec<JoinHandle<()>>,
    socket_path: PathBuf,
    tcp_addr: Option<SocketAddr>,
}

struct Shared {
    parser: UtteranceParser,
    handler: Arc<dyn CommandHandler>,
    shutdown: Arc<AtomicBool>,
    connections: AtomicUsize,
    limits: Limits,
    /// Open connections per peer key.
    peers: Mutex<HashMap<String, usize>>,
}

impl ControlServer {
    /// From the `[command]` settings: socket, group, mode, optional TCP + token,
    /// and the object vocabulary for correction.
    pub fn from_settings(settings: &CommandSettings, handler: Arc<dyn CommandHandler>) -> Result<Self, CommandError> {
        Self::start(ServerConfig::from_settings(settings)?, UtteranceParser::from_settings(settings), handler)
    }

    /// Binds the Unix socket (and TCP if configured) and starts serving.
    pub fn start(
        config: ServerConfig,
        parser: UtteranceParser,
        handler: Arc<dyn CommandHandler>,
    ) -> Result<Self, CommandError> {
        let unix = bind_unix(&config)?;
        let stop_path = super::stop_socket::path_for(&config.socket_path);
        let stop_sock = super::stop_socket::bind(&stop_path)?;
        secure(&stop_path, &config)?;
        let tcp = match &config.tcp {
            Some((addr, token)) => {
                let l = TcpListener::bind(addr).map_err(|e| CommandError::Socket {
                    path: addr.to_string(),
                    what: "bind TCP".into(),
                    source: e,
                })?;
                let bound = l.local_addr().map_err(|e| CommandError::Socket {
                    path: addr.to_string(),
                    what: "local_addr".into(),
                    source: e,
                })?;
                log::warn!("control: TCP listener on {bound}; requests need the token");
                Some((l, bound, token.clone()))
            }
            None => None,
        };
        let shutdown = Arc::new(AtomicBool::new(false));
        let shared = Arc::new(Shared {
            parser,
            handler,
            shutdown: shutdown.clone(),
            connections: AtomicUsize::new(0),
            limits: config.limits,
            peers: Mutex::new(HashMap::new()),
        });
        let mut accept_threads = Vec::new();
        accept_threads.push(
            super::stop_socket::spawn(stop_sock, shared.parser.clone(), shared.handler.clone(), shutdown.clone())
                .map_err(|e| CommandError::Socket {
                    path: stop_path.display().to_string(),
                    what: "spawn thread".into(),
                    source: e,
                })?,
        );
        {
            let shared = shared.clone();
            let path = config.socket_path.clone();
            accept_threads.push(spawn("graspd-ctl-unix", move || accept_unix(unix, shared, path))?);
        }
        let mut tcp_addr = None;
        if let Some((l, bound, token)) = tcp {
            tcp_addr = Some(bound);
            let shared = shared.clone();
            accept_threads.push(spawn("graspd-ctl-tcp", move || accept_tcp(l, shared, token))?);
        }
        log::info!("control: listening on {}", config.socket_path.display());
        Ok(ControlServer { shutdown, accept_threads, socket_path: config.socket_path, tcp_addr })
    }

    pub fn socket_path(&self) -> &Path {
        &self.socket_path
    }

    /// The bound TCP address (useful with port 0).
    pub fn tcp_addr(&self) -> Option<SocketAddr> {
        self.tcp_addr
    }

    /// Stops accepting and removes the socket file.
    pub fn shutdown(mut self) {
        self.stop();
    }

    fn stop(&mut self) {
        self.shutdown.store(true, Ordering::SeqCst);
        for t in self.accept_threads.drain(..) {
            let _ = t.join();
        }
        let _ = std::fs::remove_file(&self.socket_path);
        let _ = std::fs::remove_file(super::stop_socket::path_for(&self.socket_path));
    }
}

impl Drop for ControlServer {
    fn drop(&mut self) {
        if !self.accept_threads.is_empty() {
            self.stop();
        }
    }
}

fn spawn(name: &str, f: impl FnOnce() + Send + 'static) -> Result<JoinHandle<()>, CommandError> {
    std::thread::Builder::new().name(name.into()).spawn(f).map_err(|e| CommandError::Socket {
        path: name.into(),
        what: "spawn thread".into(),
        source: e,
    })
}

fn bind_unix(config: &ServerConfig) -> Result<UnixListener, CommandError> {
    let path = &config.socket_path;
    let err = |what: &str, e: std::io::Error| CommandError::Socket {
        path: path.display().to_string(),
        what: what.into(),
        source: e,
    };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| err("create the directory", e))?;
    }
    match std::fs::symlink_metadata(path) {
        Ok(meta) if meta.file_type().is_socket() => {
            if UnixStream::connect(path).is_ok() {
                return Err(err(
                    "in use",
                    std::io::Error::new(std::io::ErrorKind::AddrInUse, "another graspd is listening on it"),
                ));
            }
            // Left over from a crash: nobody listens on it.
            std::fs::remove_file(path).map_err(|e| err("remove the stale socket", e))?;
        }
        Ok(_) => {
            return Err(err(
                "exists",
                std::io::Error::new(std::io::ErrorKind::AlreadyExists, "it is not a socket; refusing to replace it"),
            ))
        }
        Err(_) => {}
    }
    let listener = UnixListener::bind(path).map_err(|e| err("bind", e))?;
    secure(path, config)?;
    listener.set_nonblocking(true).map_err(|e| err("set non-blocking", e))?;
    Ok(listener)
}

/// Gives a socket file the configured mode and group.
fn secure(path: &Path, config: &ServerConfig) -> Result<(), CommandError> {
    let err = |what: &str, e: std::io::Error| CommandError::Socket {
        path: path.display().to_string(),
        what: what.into(),
        source: e,
    };
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(config.socket_mode)).map_err(|e| err("chmod", e))?;
    if let Some(group) = &config.socket_group {
        let gid = group_id(group)?;
        let cpath = CString::new(path.as_os_str().as_encoded_bytes())
            .map_err(|_| err("path", std::io::ErrorKind::InvalidInput.into()))?;
        // uid -1: leave the owner alone, change only the group.
        // SAFETY: cpath is a valid NUL-terminated string.
        if unsafe { libc::chown(cpath.as_ptr(), u32::MAX, gid) } != 0 {
            return Err(err(&format!("chown to group {group}"), std::io::Error::last_os_error()));
        }
    }
    Ok(())
}

/// The connecting process's uid and pid (SO_PEERCRED), for logs and the record.
fn peer_credentials(stream: &UnixStream) -> (Option<u32>, Option<i32>) {
    let mut cred = libc::ucred { pid: 0, uid: 0, gid: 0 };
    let mut len = std::mem::size_of::<libc::ucred>() as libc::socklen_t;
    // SAFETY: cred and len are valid for getsockopt to write.
    let rc = unsafe {
        libc::getsockopt(
            stream.as_raw_fd(),
            libc::SOL_SOCKET,
            libc::SO_PEERCRED,
            &mut cred as *mut libc::ucred as *mut libc::c_void,
            &mut len,
        )
    };
    if rc == 0 {
        (Some(cred.uid), Some(cred.pid))
    } else {
        (None, None)
    }
}

/// Waits until `fd` is readable or the poll interval passes.
fn readable(fd: RawFd, timeout: Duration) -> bool {
    let mut p = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
    // SAFETY: one valid pollfd.
    unsafe { libc::poll(&mut p, 1, timeout.as_millis() as libc::c_int) > 0 }
}

fn accept_unix(listener: UnixListener, shared: Arc<Shared>, path: PathBuf) {
    while !shared.shutdown.load(Ordering::SeqCst) {
        if !readable(listener.as_raw_fd(), POLL_INTERVAL) {
            continue;
        }
        match listener.accept() {
            Ok((stream, _)) => {
                let (uid, pid) = peer_credentials(&stream);
                let peer = format!("uid {}", uid.map_or("?".into(), |u| u.to_string()));
                if let Err(why) = admit(&shared, &peer) {
                    let _ = stream.set_nonblocking(false);
                    refuse(&stream, &why);
                    continue;
                }
                let shared2 = shared.clone();
                start_connection(&shared, peer, move || {
                    let shared = shared2;
                    // Blocking reads with a timeout, so the thread notices shutdown.
                    if let Err(e) =
                        stream.set_nonblocking(false).and_then(|_| stream.set_read_timeout(Some(POLL_INTERVAL)))
                    {
                        log::warn!("control: {e}");
                        return;
                    }
                    match stream.try_clone() {
                        Ok(w) => serve(stream, w, &shared, Origin::Socket { uid, pid }, None),
                        Err(e) => log::warn!("control: clone stream: {e}"),
                    }
                });
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
            Err(e) => {
                log::warn!("control: accept on {}: {e}", path.display());
                std::thread::sleep(POLL_INTERVAL);
            }
        }
    }
}

fn accept_tcp(listener: TcpListener, shared: Arc<Shared>, token: String) {
    let _ = listener.set_nonblocking(true);
    let token = Arc::new(token);
    while !shared.shutdown.load(Ordering::SeqCst) {
        if !readable(listener.as_raw_fd(), POLL_INTERVAL) {
            continue;
        }
        match listener.accept() {
            Ok((stream, peer)) => {
                let key = peer.ip().to_string();
                if let Err(why) = admit(&shared, &key) {
                    let _ = stream.set_nonblocking(false);
                    refuse(&stream, &why);
                    continue;
                }
                let shared2 = shared.clone();
                let token = token.clone();
                start_connection(&shared, key, move || {
                    let shared = shared2;
                    let _ = stream.set_nonblocking(false);
                    let _ = stream.set_read_timeout(Some(POLL_INTERVAL));
                    let _ = stream.set_nodelay(true);
                    match stream.try_clone() {
                        Ok(w) => serve(stream, w, &shared, Origin::Tcp { peer: peer.to_string() }, Some(&token)),
                        Err(e) => log::warn!("control: clone stream: {e}"),
                    }
                });
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
            Err(e) => {
                log::warn!("control: TCP accept: {e}");
                std::thread::sleep(POLL_INTERVAL);
            }
        }
    }
}

/// Counts a new connection in, or says why it is refused (full, or this peer
/// holds its share).
fn admit(shared: &Shared, peer: &str) -> Result<(), String> {
    let l = &shared.limits;
    let mut peers = shared.peers.lock().unwrap_or_else(|p| p.into_inner());
    let mine = peers.get(peer).copied().unwrap_or(0);
    let why = if shared.connections.load(Ordering::SeqCst) >= l.max_connections {
        format!("too many connections (at most {})", l.max_connections)
    } else if mine >= l.max_per_peer {
        format!("too many connections from {peer} (at most {} each)", l.max_per_peer)
    } else {
        shared.connections.fetch_add(1, Ordering::SeqCst);
        peers.insert(peer.to_string(), mine + 1);
        return Ok(());
    };
    log::warn!("control: refusing a connection: {why}");
    Err(format!("{why}; stop still goes through the stop socket"))
}

fn release(shared: &Shared, peer: &str) {
    shared.connections.fetch_sub(1, Ordering::SeqCst);
    let mut peers = shared.peers.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(n) = peers.get_mut(peer) {
        *n -= 1;
        if *n == 0 {
            peers.remove(peer);
        }
    }
}

/// Runs `serve` on its own thread; the connection was admitted for `peer`.
fn start_connection(shared: &Arc<Shared>, peer: String, serve: impl FnOnce() + Send + 'static) {
    let s = shared.clone();
    let p = peer.clone();
    let spawned = std::thread::Builder::new().name("graspd-ctl-conn".into()).spawn(move || {
        serve();
        release(&s, &p);
    });
    if let Err(e) = spawned {
        release(shared, &peer);
        log::warn!("control: cannot start a connection thread: {e}");
    }
}

fn refuse(mut w: impl Write, why: &str) {
    let _ = w.write_all(Response::error(why).to_line().as_bytes());
}

/// A stream whose reads time out, so the serving thread sees shutdown.
trait TimedRead: Read + AsRawFd {}
impl TimedRead for UnixStream {}
impl TimedRead for TcpStream {}

/// Serves one connection: a reply line for every request line, until EOF.
fn serve<R: TimedRead, W: Write>(reader: R, mut writer: W, shared: &Shared, origin: Origin, token: Option<&str>) {
    let fd = reader.as_raw_fd();
    let mut reader = BufReader::new(reader);
    let mut line = Vec::new();
    let limits = shared.limits;
    // Since the last answer (idle) / since the first byte of the line in progress.
    let mut idle_since = Instant::now();
    let mut line_started: Option<Instant> = None;
    loop {
        if shared.shutdown.load(Ordering::SeqCst) {
            return;
        }
        let cut = match line_started {
            Some(t) if t.elapsed() >= limits.line_timeout => {
                Some(format!("request not finished within {:.1} s; closing", limits.line_timeout.as_secs_f64()))
            }
            None if idle_since.elapsed() >= limits.idle_timeout => {
                Some(format!("idle for {:.1} s; closing", limits.idle_timeout.as_secs_f64()))
            }
            _ => None,
        };
        if let Some(why) = cut {
            log::debug!("control: {origin:?}: {why}");
            let _ = writer.write_all(Response::error(why).to_line().as_bytes());
            return;
        }
        if !line.is_empty() && line_started.is_none() {
            line_started = Some(Instant::now());
        }
        // Wait with a timeout rather than block, so shutdown is noticed.
        if reader.buffer().is_empty() && !readable(fd, POLL_INTERVAL) {
            continue;
        }
        let limit = (MAX_LINE + 1 - line.len()) as u64;
        match (&mut reader).take(limit).read_until(b'\n', &mut line) {
            Ok(0) => return,                                                            // EOF
            Ok(_) if line.last() != Some(&b'\n') && line.len() <= MAX_LINE => continue, // partial line
            Ok(_) => {}
            // Timeouts keep the bytes read so far in `line`; look at shutdown and go on.
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::Interrupted | std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                continue
            }
            Err(e) => {
                log::debug!("control: read: {e}");
                return;
            }
        }
        if line.len() > MAX_LINE {
            let _ =
                writer.write_all(Response::error(format!("request longer than {MAX_LINE} bytes")).to_line().as_bytes());
            return;
        }
        let response = answer(&line, shared, &origin, token);
        line.clear();
        line_started = None;
        idle_since = Instant::now();
        if writer.write_all(response.to_line().as_bytes()).and_then(|_| writer.flush()).is_err() {
            return;
        }
    }
}

/// Compares without an early exit, so timing does not reveal the token.
fn token_matches(given: &str, expected: &str) -> bool {
    let (a, b) = (given.as_bytes(), expected.as_bytes());
    let mut diff = a.len() ^ b.len();
    for i in 0..a.len().max(b.len()) {
        diff |= (a.get(i).copied().unwrap_or(0) ^ b.get(i).copied().unwrap_or(0)) as usize;
    }
    diff == 0
}

fn answer(line: &[u8], shared: &Shared, origin: &Origin, token: Option<&str>) -> Response {
    let Ok(text) = std::str::from_utf8(line) else {
        return Response::error("bad request: not UTF-8");
    };
    let text = text.trim();
    if text.is_empty() {
        return Response::error("bad request: empty line");
    }
    let wire = match WireRequest::from_line(text) {
        Ok(w) => w,
        Err(e) => return Response::error(e.to_string()),
    };
    if let Some(expected) = token {
        if !wire.token.as_deref().is_some_and(|t| token_matches(t, expected)) {
            log::warn!("control: {origin:?}: missing or wrong token");
            return Response::error("missing or wrong token");
        }
    }
    match Request::from_wire(&wire, &shared.parser, origin.clone()) {
        Ok(req) => {
            log::info!("control: {:?} from {origin:?}", req.command);
            shared.handler.handle(req)
        }
        Err(e) => {
            log::info!("control: refused {text:?}: {e}");
            Response::error(e.to_string())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn token_comparison() {
        assert!(token_matches("abcdefgh", "abcdefgh"));
        assert!(!token_matches("abcdefgh", "abcdefgX"));
        assert!(!token_matches("abc", "abcdefgh"));
        assert!(!token_matches("", "abcdefgh"));
    }

    #[test]
    fn groups_resolve_by_name() {
        assert_eq!(group_id("root").unwrap(), 0);
        let e = group_id("no-such-group-graspd").unwrap_err().to_string();
        assert!(e.contains("does not exist"), "{e}");
    }

    #[test]
    fn token_file_rules() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("t");
        std::fs::write(&p, "short\n").unwrap();
        assert!(read_token(&p).unwrap_err().to_string().contains("at least 16"));
        std::fs::write(&p, "0123456789abcdef0123\nignored\n").unwrap();
        assert_eq!(read_token(&p).unwrap(), "0123456789abcdef0123");
        assert!(read_token(&d.path().join("missing")).is_err());
    }
}
