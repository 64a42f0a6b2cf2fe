//! The control socket server and its client.
//!
//! A Unix-domain socket (mode and group from the settings, so only the operator
//! group can command the arm) and, only when configured, a TCP listener whose
//! requests must carry a token. One thread accepts per listener, one thread serves
//! each connection; a malformed line gets an error reply and the connection stays up.
use super::protocol::{CommandHandler, Origin, Request, Response, WireRequest};
use super::settings::CommandSettings;
use super::utterance::UtteranceParser;
use super::CommandError;
use std::ffi::CString;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::os::unix::fs::{FileTypeExt, PermissionsExt};
use std::os::unix::io::{AsRawFd, RawFd};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// Longest request line accepted; a client sending more is cut off.
pub const MAX_LINE: usize = 64 * 1024;
/// Connections served at once; more are answered with an error and closed.
pub const MAX_CONNECTIONS: usize = 32;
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
}

impl ServerConfig {
    /// From the settings, reading the token file when TCP is on.
    pub fn from_settings(s: &CommandSettings) -> Result<Self, CommandError> {
        let tcp = match (&s.tcp_listen, &s.tcp_token_file) {
            (Some(addr), Some(file)) => {
                let addr: SocketAddr = addr.parse().map_err(|_| {
                    CommandError::BadRequest(format!("tcp_listen {addr:?} is not address:port"))
                })?;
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
        })
    }
}

/// Reads the TCP token: the file's first line, at least 16 characters.
pub fn read_token(path: &Path) -> Result<String, CommandError> {
    let text = std::fs::read_to_string(path).map_err(|e| CommandError::Token {
        path: path.into(),
        reason: e.to_string(),
    })?;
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
        let rc = unsafe {
            libc::getgrnam_r(
                cname.as_ptr(),
                &mut grp,
                buf.as_mut_ptr(),
                buf.len(),
                &mut result,
            )
        };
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
}

impl ControlServer {
    /// From the `[command]` settings: socket, group, mode, optional TCP + token,
    /// and the object vocabulary for correction.
    pub fn from_settings(
        settings: &CommandSettings,
        handler: Arc<dyn CommandHandler>,
    ) -> Result<Self, CommandError> {
        Self::start(
            ServerConfig::from_settings(settings)?,
            UtteranceParser::from_settings(settings),
            handler,
        )
    }

    /// Binds the Unix socket (and TCP if configured) and starts serving.
    pub fn start(
        config: ServerConfig,
        parser: UtteranceParser,
        handler: Arc<dyn CommandHandler>,
    ) -> Result<Self, CommandError> {
        let unix = bind_unix(&config)?;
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
        });
        let mut accept_threads = Vec::new();
        {
            let shared = shared.clone();
            let path = config.socket_path.clone();
            accept_threads.push(spawn("graspd-ctl-unix", move || {
                accept_unix(unix, shared, path)
            })?);
        }
        let mut tcp_addr = None;
        if let Some((l, bound, token)) = tcp {
            tcp_addr = Some(bound);
            let shared = shared.clone();
            accept_threads.push(spawn("graspd-ctl-tcp", move || {
                accept_tcp(l, shared, token)
            })?);
        }
        log::info!("control: listening on {}", config.socket_path.display());
        Ok(ControlServer {
            shutdown,
            accept_threads,
            socket_path: config.socket_path,
            tcp_addr,
        })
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
    std::thread::Builder::new()
        .name(name.into())
        .spawn(f)
        .map_err(|e| CommandError::Socket {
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
                    std::io::Error::new(
                        std::io::ErrorKind::AddrInUse,
                        "another graspd is listening on it",
                    ),
                ));
            }
            // Left over from a crash: nobody listens on it.
            std::fs::remove_file(path).map_err(|e| err("remove the stale socket", e))?;
        }
        Ok(_) => {
            return Err(err(
                "exists",
                std::io::Error::new(
                    std::io::ErrorKind::AlreadyExists,
                    "it is not a socket; refusing to replace it",
                ),
            ))
        }
        Err(_) => {}
    }
    let listener = UnixListener::bind(path).map_err(|e| err("bind", e))?;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(config.socket_mode))
        .map_err(|e| err("chmod", e))?;
    if let Some(group) = &config.socket_group {
        let gid = group_id(group)?;
        let cpath = CString::new(path.as_os_str().as_encoded_bytes())
            .map_err(|_| err("path", std::io::ErrorKind::InvalidInput.into()))?;
        // uid -1: leave the owner alone, change only the group.
        // SAFETY: cpath is a valid NUL-terminated string.
        if unsafe { libc::chown(cpath.as_ptr(), u32::MAX, gid) } != 0 {
            return Err(err(
                &format!("chown to group {group}"),
                std::io::Error::last_os_error(),
            ));
        }
    }
    listener
        .set_nonblocking(true)
        .map_err(|e| err("set non-blocking", e))?;
    Ok(listener)
}

/// The connecting process's uid and pid (SO_PEERCRED), for logs and the record.
fn peer_credentials(stream: &UnixStream) -> (Option<u32>, Option<i32>) {
    let mut cred = libc::ucred {
        pid: 0,
        uid: 0,
        gid: 0,
    };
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
    let mut p = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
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
                if !admit(&shared) {
                    let _ = stream.set_nonblocking(false);
                    refuse_full(&stream);
                    continue;
                }
                let shared2 = shared.clone();
                start_connection(&shared, move || {
                    let shared = shared2;
                    // Blocking reads with a timeout, so the thread notices shutdown.
                    if let Err(e) = stream
                        .set_nonblocking(false)
                        .and_then(|_| stream.set_read_timeout(Some(POLL_INTERVAL)))
                    {
                        log::warn!("control: {e}");
                        return;
                    }
                    match stream.try_clone() {
                        Ok(w) => {
                            let (uid, pid) = peer_credentials(&stream);
                            serve(stream, w, &shared, Origin::Socket { uid, pid }, None)
                        }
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
                if !admit(&shared) {
                    let _ = stream.set_nonblocking(false);
                    refuse_full(&stream);
                    continue;
                }
                let shared2 = shared.clone();
                let token = token.clone();
                start_connection(&shared, move || {
                    let shared = shared2;
                    let _ = stream.set_nonblocking(false);
                    let _ = stream.set_read_timeout(Some(POLL_INTERVAL));
                    let _ = stream.set_nodelay(true);
                    match stream.try_clone() {
                        Ok(w) => serve(
                            stream,
                            w,
                            &shared,
                            Origin::Tcp {
                                peer: peer.to_string(),
                            },
                            Some(&token),
                        ),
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

/// Counts a new connection in; false (and the caller refuses it) when full.
fn admit(shared: &Shared) -> bool {
    if shared.connections.fetch_add(1, Ordering::SeqCst) >= MAX_CONNECTIONS {
        shared.connections.fetch_sub(1, Ordering::SeqCst);
        log::warn!("control: {MAX_CONNECTIONS} connections open; refusing another");
        return false;
    }
    true
}

/// Runs `serve` on its own thread; the connection was admitted.
fn start_connection(shared: &Arc<Shared>, serve: impl FnOnce() + Send + 'static) {
    let s = shared.clone();
    let spawned = std::thread::Builder::new()
        .name("graspd-ctl-conn".into())
        .spawn(move || {
            serve();
            s.connections.fetch_sub(1, Ordering::SeqCst);
        });
    if let Err(e) = spawned {
        shared.connections.fetch_sub(1, Ordering::SeqCst);
        log::warn!("control: cannot start a connection thread: {e}");
    }
}

fn refuse_full(mut w: impl Write) {
    let _ = w.write_all(
        Response::error(format!("too many connections (at most {MAX_CONNECTIONS})"))
            .to_line()
            .as_bytes(),
    );
}

/// A stream whose reads time out, so the serving thread sees shutdown.
trait TimedRead: Read + AsRawFd {}
impl TimedRead for UnixStream {}
impl TimedRead for TcpStream {}

/// Serves one connection: a reply line for every request line, until EOF.
fn serve<R: TimedRead, W: Write>(
    reader: R,
    mut writer: W,
    shared: &Shared,
    origin: Origin,
    token: Option<&str>,
) {
    let fd = reader.as_raw_fd();
    let mut reader = BufReader::new(reader);
    let mut line = Vec::new();
    loop {
        if shared.shutdown.load(Ordering::SeqCst) {
            return;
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
                    std::io::ErrorKind::Interrupted
                        | std::io::ErrorKind::WouldBlock
                        | std::io::ErrorKind::TimedOut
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
            let _ = writer.write_all(
                Response::error(format!("request longer than {MAX_LINE} bytes"))
                    .to_line()
                    .as_bytes(),
            );
            return;
        }
        let response = answer(&line, shared, &origin, token);
        line.clear();
        if writer
            .write_all(response.to_line().as_bytes())
            .and_then(|_| writer.flush())
            .is_err()
        {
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
        if !wire
            .token
            .as_deref()
            .is_some_and(|t| token_matches(t, expected))
        {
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

/// Sends one request to the daemon's Unix socket and returns its reply. Without
/// `wait` the reply must come within 30 s; with it, there is no limit.
pub fn send(socket_path: &Path, request: &WireRequest) -> Result<Response, CommandError> {
    let target = socket_path.display().to_string();
    let cerr = |what: &str, e| CommandError::Client {
        target: target.clone(),
        what: what.into(),
        source: e,
    };
    let stream = UnixStream::connect(socket_path)
        .map_err(|e| cerr("connect (is graspd running, and are you in its group?)", e))?;
    let timeout = if request.wait {
        None
    } else {
        Some(Duration::from_secs(30))
    };
    stream
        .set_read_timeout(timeout)
        .map_err(|e| cerr("set timeout", e))?;
    exchange(&stream, &stream, request, &target)
}

/// Like [`send`], over the TCP listener (the request must carry the token).
pub fn send_tcp(addr: SocketAddr, request: &WireRequest) -> Result<Response, CommandError> {
    let target = addr.to_string();
    let stream = TcpStream::connect_timeout(&addr, Duration::from_secs(5)).map_err(|e| {
        CommandError::Client {
            target: target.clone(),
            what: "connect".into(),
            source: e,
        }
    })?;
    let timeout = if request.wait {
        None
    } else {
        Some(Duration::from_secs(30))
    };
    let _ = stream.set_read_timeout(timeout);
    exchange(&stream, &stream, request, &target)
}

fn exchange<R: Read, W: Write>(
    r: R,
    mut w: W,
    request: &WireRequest,
    target: &str,
) -> Result<Response, CommandError> {
    let cerr = |what: &str, e| CommandError::Client {
        target: target.into(),
        what: what.into(),
        source: e,
    };
    let mut line =
        serde_json::to_string(request).map_err(|e| CommandError::BadRequest(e.to_string()))?;
    line.push('\n');
    w.write_all(line.as_bytes())
        .and_then(|_| w.flush())
        .map_err(|e| cerr("send", e))?;
    let mut reply = String::new();
    BufReader::new(r.take(MAX_LINE as u64 * 16))
        .read_line(&mut reply)
        .map_err(|e| cerr("read the reply", e))?;
    if reply.is_empty() {
        return Err(CommandError::BadResponse {
            target: target.into(),
            reason: "connection closed without a reply".into(),
        });
    }
    serde_json::from_str(&reply).map_err(|e| CommandError::BadResponse {
        target: target.into(),
        reason: format!("{e}: {reply:?}"),
    })
}

/// What `graspd grasp TEXT [--json] [--wait]` does: sends the grasp and returns the
/// text to print and whether the daemon accepted it (for the exit code).
pub fn grasp_cli(
    socket_path: &Path,
    text: &str,
    wait: bool,
    json: bool,
) -> Result<(String, bool), CommandError> {
    let response = send(socket_path, &WireRequest::from_cli_text(text, wait))?;
    let out = if json {
        response.to_line().trim_end().to_string()
    } else {
        response.to_human()
    };
    Ok((out, response.ok))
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
        assert!(read_token(&p)
            .unwrap_err()
            .to_string()
            .contains("at least 16"));
        std::fs::write(&p, "0123456789abcdef0123\nignored\n").unwrap();
        assert_eq!(read_token(&p).unwrap(), "0123456789abcdef0123");
        assert!(read_token(&d.path().join("missing")).is_err());
    }
}
