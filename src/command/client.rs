//! The control socket's client side: what `graspd grasp …` runs.
//!
//! A stop goes first to the daemon's stop socket (a datagram, which no crowd of
//! open connections can lock out; see [`super::stop_socket`]), then, if there is
//! none, over the control socket like any request.
use super::protocol::{Response, WireRequest};
use super::socket::MAX_LINE;
use super::CommandError;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::os::unix::net::UnixStream;
use std::path::Path;
use std::time::Duration;

/// Sends one request to the daemon's Unix socket and returns its reply. Without
/// `wait` the reply must come within 30 s; with it, there is no limit.
pub fn send(socket_path: &Path, request: &WireRequest) -> Result<Response, CommandError> {
    let target = socket_path.display().to_string();
    let cerr = |what: &str, e| CommandError::Client { target: target.clone(), what: what.into(), source: e };
    let stream = UnixStream::connect(socket_path)
        .map_err(|e| cerr("connect (is graspd running, and are you in its group?)", e))?;
    let timeout = if request.wait { None } else { Some(Duration::from_secs(30)) };
    stream.set_read_timeout(timeout).map_err(|e| cerr("set timeout", e))?;
    exchange(&stream, &stream, request, &target)
}

/// Like [`send`], over the TCP listener (the request must carry the token).
pub fn send_tcp(addr: SocketAddr, request: &WireRequest) -> Result<Response, CommandError> {
    let target = addr.to_string();
    let stream = TcpStream::connect_timeout(&addr, Duration::from_secs(5)).map_err(|e| CommandError::Client {
        target: target.clone(),
        what: "connect".into(),
        source: e,
    })?;
    let timeout = if request.wait { None } else { Some(Duration::from_secs(30)) };
    let _ = stream.set_read_timeout(timeout);
    exchange(&stream, &stream, request, &target)
}

fn exchange<R: Read, W: Write>(r: R, mut w: W, request: &WireRequest, target: &str) -> Result<Response, CommandError> {
    let cerr = |what: &str, e| CommandError::Client { target: target.into(), what: what.into(), source: e };
    let mut line = serde_json::to_string(request).map_err(|e| CommandError::BadRequest(e.to_string()))?;
    line.push('\n');
    // A server that refuses the connection (too many) answers and closes before
    // reading: the send then fails, but its answer is there to read.
    let sent = w.write_all(line.as_bytes()).and_then(|_| w.flush());
    let mut reply = String::new();
    let read = BufReader::new(r.take(MAX_LINE as u64 * 16)).read_line(&mut reply);
    match (sent, read) {
        (_, Ok(_)) if !reply.is_empty() => {}
        (Err(e), _) => return Err(cerr("send", e)),
        (Ok(()), Err(e)) => return Err(cerr("read the reply", e)),
        (Ok(()), Ok(_)) => {}
    }
    if reply.is_empty() {
        return Err(CommandError::BadResponse {
            target: target.into(),
            reason: "connection closed without a reply".into(),
        });
    }
    serde_json::from_str(&reply)
        .map_err(|e| CommandError::BadResponse { target: target.into(), reason: format!("{e}: {reply:?}") })
}

/// What `graspd grasp TEXT [--json] [--wait]` does: sends the grasp and returns the
/// text to print and whether the daemon accepted it (for the exit code).
pub fn grasp_cli(socket_path: &Path, text: &str, wait: bool, json: bool) -> Result<(String, bool), CommandError> {
    let request = WireRequest::from_cli_text(text, wait);
    // A stop goes through the stop socket, which busy connections cannot block.
    let is_stop = matches!(
        super::UtteranceParser::default().parse(text),
        Ok(p) if p.command == super::Command::Stop
    );
    let response = match is_stop.then(|| super::stop_socket::send_stop(socket_path, &request)) {
        Some(Some(r)) => r?,
        _ => send(socket_path, &request)?,
    };
    let out = if json { response.to_line().trim_end().to_string() } else { response.to_human() };
    Ok((out, response.ok))
}
