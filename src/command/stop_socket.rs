//! The stop socket: a Unix datagram socket beside the control socket
//! (`control.sock` → `control.sock.stop`, same mode and group) that serves only
//! stop. A datagram is a whole request or nothing, and the socket holds no
//! connections, so no number of idle, slow or hostile clients on the control
//! socket can keep a stop out. One thread serves it; a request that is not a
//! stop is answered with an error.
use super::protocol::{CommandHandler, Origin, Request, Response, WireRequest};
use super::utterance::{Command, UtteranceParser};
use super::CommandError;
use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// Largest stop request accepted (a stop line is a few dozen bytes).
const MAX_DATAGRAM: usize = 4096;
const POLL: Duration = Duration::from_millis(200);
/// How long the client waits for the daemon's answer (Stop waits ≤ 1 s on the arm).
const REPLY_TIMEOUT: Duration = Duration::from_secs(10);

/// The stop socket that belongs to a control socket path.
pub fn path_for(control: &Path) -> PathBuf {
    let mut name = control.as_os_str().to_owned();
    name.push(".stop");
    PathBuf::from(name)
}

/// Binds the datagram socket (the caller sets its mode and group).
pub(crate) fn bind(path: &Path) -> Result<UnixDatagram, CommandError> {
    let err = |what: &str, e| CommandError::Socket { path: path.display().to_string(), what: what.into(), source: e };
    // A leftover of ours (the control socket beside it was found unused first);
    // anything that is not a socket is left alone.
    use std::os::unix::fs::FileTypeExt;
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.file_type().is_socket() => {
            std::fs::remove_file(path).map_err(|e| err("remove the stale stop socket", e))?
        }
        Ok(_) => {
            return Err(err(
                "exists",
                std::io::Error::new(std::io::ErrorKind::AlreadyExists, "it is not a socket; refusing to replace it"),
            ))
        }
        Err(_) => {}
    }
    let sock = UnixDatagram::bind(path).map_err(|e| err("bind", e))?;
    sock.set_read_timeout(Some(POLL)).map_err(|e| err("set timeout", e))?;
    Ok(sock)
}

/// Serves stop datagrams until `shutdown`.
pub(crate) fn serve(sock: UnixDatagram, parser: &UtteranceParser, handler: &dyn CommandHandler, shutdown: &AtomicBool) {
    let mut buf = vec![0u8; MAX_DATAGRAM + 1];
    while !shutdown.load(Ordering::SeqCst) {
        let (n, from) = match sock.recv_from(&mut buf) {
            Ok(got) => got,
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut | std::io::ErrorKind::Interrupted
                ) =>
            {
                continue
            }
            Err(e) => {
                log::warn!("stop socket: {e}");
                std::thread::sleep(POLL);
                continue;
            }
        };
        let response = if n > MAX_DATAGRAM {
            Response::error(format!("request longer than {MAX_DATAGRAM} bytes"))
        } else {
            answer(&buf[..n], parser, handler)
        };
        reply(&sock, &from, &response);
    }
}

fn answer(bytes: &[u8], parser: &UtteranceParser, handler: &dyn CommandHandler) -> Response {
    let Ok(text) = std::str::from_utf8(bytes) else {
        return Response::error("bad request: not UTF-8");
    };
    let request = WireRequest::from_line(text.trim())
        .and_then(|w| Request::from_wire(&w, parser, Origin::Socket { uid: None, pid: None }));
    match request {
        Ok(r) if r.command == Command::Stop => {
            log::info!("stop socket: stop");
            handler.handle(r)
        }
        Ok(r) => Response::error(format!(
            "the stop socket serves only stop, not {}; use the control socket",
            r.command.name()
        )),
        Err(e) => Response::error(e.to_string()),
    }
}

fn reply(sock: &UnixDatagram, to: &SocketAddr, response: &Response) {
    // A client that bound no address cannot be answered; its stop still ran.
    if to.is_unnamed() {
        return;
    }
    if let Err(e) = sock.send_to_addr(response.to_line().as_bytes(), to) {
        log::debug!("stop socket: reply: {e}");
    }
}

/// Sends a stop request to the stop socket of `control`; `None` when the daemon
/// has none (an older daemon), so the caller falls back to the control socket.
pub fn send_stop(control: &Path, request: &WireRequest) -> Option<Result<Response, CommandError>> {
    let path = path_for(control);
    if !path.exists() {
        return None;
    }
    let target = path.display().to_string();
    let cerr = |what: &str, e| CommandError::Client { target: target.clone(), what: what.into(), source: e };
    Some((|| {
        // An abstract address (Linux): nothing to clean up, unique per call.
        use std::os::linux::net::SocketAddrExt;
        static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let name = format!("graspd-stop-client-{}-{}", std::process::id(), N.fetch_add(1, Ordering::SeqCst));
        let me = SocketAddr::from_abstract_name(name.as_bytes()).map_err(|e| cerr("address", e))?;
        let sock = UnixDatagram::bind_addr(&me).map_err(|e| cerr("bind", e))?;
        sock.set_read_timeout(Some(REPLY_TIMEOUT)).map_err(|e| cerr("set timeout", e))?;
        let line = serde_json::to_string(request).map_err(|e| CommandError::BadRequest(e.to_string()))?;
        sock.send_to(line.as_bytes(), &path).map_err(|e| cerr("send (are you in graspd's group?)", e))?;
        let mut buf = vec![0u8; MAX_DATAGRAM * 16];
        let n = sock.recv(&mut buf).map_err(|e| cerr("read the reply", e))?;
        serde_json::from_slice(&buf[..n]).map_err(|e| CommandError::BadResponse {
            target: target.clone(),
            reason: format!("{e}: {:?}", String::from_utf8_lossy(&buf[..n])),
        })
    })())
}

/// Starts the stop socket's thread.
pub(crate) fn spawn(
    sock: UnixDatagram,
    parser: UtteranceParser,
    handler: Arc<dyn CommandHandler>,
    shutdown: Arc<AtomicBool>,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name("graspd-ctl-stop".into())
        .spawn(move || serve(sock, &parser, handler.as_ref(), &shutdown))
}
