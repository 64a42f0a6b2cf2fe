//! The control socket over real Unix (and loopback TCP) sockets in a tempdir.
use graspd::command::socket::{grasp_cli, send, send_tcp, ControlServer, ServerConfig, MAX_LINE};
use graspd::command::utterance::{Command, UtteranceParser, Vocabulary};
use graspd::command::{ChannelHandler, CommandHandler, Request, Response, WireRequest};
use std::io::{BufRead, BufReader, Write};
use std::os::unix::fs::{FileTypeExt, MetadataExt, PermissionsExt};
use std::os::unix::net::UnixStream;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// A daemon stand-in: numbers grasps, remembers every request, and for `wait`
/// answers only after `release` is signalled (so a waiting client blocks).
struct Daemon {
    seen: Mutex<Vec<Request>>,
    gate: (crossbeam_channel::Sender<()>, crossbeam_channel::Receiver<()>),
}

impl Daemon {
    fn new() -> Arc<Self> {
        Arc::new(Daemon { seen: Mutex::new(Vec::new()), gate: crossbeam_channel::unbounded() })
    }
    fn commands(&self) -> Vec<Command> {
        self.seen.lock().unwrap().iter().map(|r| r.command.clone()).collect()
    }
}

impl CommandHandler for Daemon {
    fn handle(&self, r: Request) -> Response {
        let wait = r.wait;
        let cmd = r.command.clone();
        let id = {
            let mut s = self.seen.lock().unwrap();
            s.push(r);
            s.len() as u64
        };
        match cmd {
            Command::Grasp { object } if wait => {
                self.gate.1.recv_timeout(Duration::from_secs(10)).expect("test released the wait");
                Response::ok(Some(id)).with("outcome", "grasped").with("object", object)
            }
            Command::Grasp { object } => Response::ok(Some(id)).with("state", "queued").with("object", object),
            Command::Stop => Response::ok(None).with("state", "stopped"),
            Command::Status => Response::ok(None).with("state", "idle"),
            Command::Last => Response::error("no command has run yet"),
        }
    }
}

fn start(dir: &std::path::Path, handler: Arc<dyn CommandHandler>, tcp: Option<String>) -> ControlServer {
    let config = ServerConfig {
        socket_path: dir.join("run/graspd/control.sock"),
        socket_group: Some(group_name_of_self()),
        socket_mode: 0o660,
        tcp: tcp.map(|t| ("127.0.0.1:0".parse().unwrap(), t)),
        limits: Default::default(),
    };
    let parser = UtteranceParser::new(Vocabulary::new(&["red cup", "banana", "tennis ball"]), false);
    ControlServer::start(config, parser, handler).unwrap()
}

/// A control socket (Unix only) under `dir` serving a fresh fake daemon, and its path.
fn serve_unix(dir: &std::path::Path) -> (Arc<Daemon>, ControlServer, std::path::PathBuf) {
    let daemon = Daemon::new();
    let server = start(dir, daemon.clone(), None);
    let path = server.socket_path().to_path_buf();
    (daemon, server, path)
}

/// The name of this process's group, which it may chown a file to.
fn group_name_of_self() -> String {
    let gid = unsafe { libc::getegid() };
    let g = unsafe { libc::getgrgid(gid) };
    assert!(!g.is_null());
    unsafe { std::ffi::CStr::from_ptr((*g).gr_name) }.to_string_lossy().into_owned()
}

fn line_client(path: &std::path::Path) -> (UnixStream, BufReader<UnixStream>) {
    let s = UnixStream::connect(path).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let r = BufReader::new(s.try_clone().unwrap());
    (s, r)
}

fn ask(w: &mut UnixStream, r: &mut BufReader<UnixStream>, line: &[u8]) -> serde_json::Value {
    w.write_all(line).unwrap();
    let mut reply = String::new();
    r.read_line(&mut reply).unwrap();
    serde_json::from_str(&reply).unwrap_or_else(|e| panic!("{e}: {reply:?}"))
}

#[test]
fn socket_has_mode_and_group_and_serves_requests() {
    let dir = tempfile::tempdir().unwrap();
    let (daemon, server, path) = serve_unix(dir.path());
    let meta = std::fs::metadata(&path).unwrap();
    assert!(meta.file_type().is_socket());
    assert_eq!(meta.permissions().mode() & 0o777, 0o660);
    assert_eq!(meta.gid(), unsafe { libc::getegid() });

    let r = send(&path, &WireRequest::grasp_object("red cpu", false)).unwrap();
    assert!(r.ok && r.id == Some(1), "{r:?}");
    assert_eq!(r.fields["object"], "red cup", "vocabulary correction happens before the daemon");
    let r = send(&path, &WireRequest::grasp_utterance("please grab a tennis ball", false)).unwrap();
    assert_eq!(r.fields["object"], "tennis ball");
    assert_eq!(send(&path, &WireRequest::simple("status")).unwrap().fields["state"], "idle");
    let r = send(&path, &WireRequest::simple("last")).unwrap();
    assert_eq!((r.ok, r.error.as_deref()), (false, Some("no command has run yet")));
    assert_eq!(send(&path, &WireRequest::simple("stop")).unwrap().fields["state"], "stopped");
    assert_eq!(
        daemon.commands(),
        vec![
            Command::Grasp { object: "red cup".into() },
            Command::Grasp { object: "tennis ball".into() },
            Command::Status,
            Command::Last,
            Command::Stop
        ]
    );
    let req = &daemon.seen.lock().unwrap()[0];
    assert_eq!(req.corrected_from.as_deref(), Some("red cpu"));
    // The record can say who asked: the peer's uid and pid from SO_PEERCRED.
    assert_eq!(
        req.origin,
        graspd::command::Origin::Socket { uid: Some(unsafe { libc::geteuid() }), pid: Some(std::process::id() as i32) }
    );

    server.shutdown();
    assert!(!path.exists(), "socket file removed at shutdown");
}

#[test]
fn malformed_lines_get_errors_and_the_connection_survives() {
    let dir = tempfile::tempdir().unwrap();
    let daemon = Daemon::new();
    let server = start(dir.path(), daemon.clone(), None);
    let (mut w, mut r) = line_client(server.socket_path());
    for (line, why) in [
        (&b"this is not json\n"[..], "not a request object"),
        (b"{\"cmd\":\"grasp\"\n", "not a request object"),
        (b"\xff\xfe\n", "not UTF-8"),
        (b"\n", "empty line"),
        (b"{\"cmd\":\"fly\"}\n", "unknown cmd"),
        (b"{\"cmd\":\"grasp\",\"utterance\":\"hello there\"}\n", "expected a grasp verb"),
        (b"{\"cmd\":\"grasp\",\"object\":\"cup\",\"extra\":1}\n", "unknown field"),
    ] {
        let v = ask(&mut w, &mut r, line);
        assert_eq!(v["ok"], false, "{line:?}");
        assert!(v["error"].as_str().unwrap().contains(why), "{line:?}: {v}");
    }
    // Same connection still works, and a request split across writes is joined.
    w.write_all(b"{\"cmd\":\"grasp\",").unwrap();
    std::thread::sleep(Duration::from_millis(50));
    let v = ask(&mut w, &mut r, b"\"object\":\"banana\"}\n");
    assert_eq!(v["ok"], true, "{v}");
    assert_eq!(daemon.commands(), vec![Command::Grasp { object: "banana".into() }], "no bad line reached the daemon");
    // An over-long line is refused and that connection closed; the server lives on.
    let mut big = vec![b'x'; MAX_LINE + 10];
    big.push(b'\n');
    let v = ask(&mut w, &mut r, &big);
    assert!(v["error"].as_str().unwrap().contains("longer than"), "{v}");
    let mut rest = String::new();
    assert_eq!(r.read_line(&mut rest).unwrap_or(0), 0, "connection closed after an over-long line");
    assert!(send(server.socket_path(), &WireRequest::simple("status")).unwrap().ok);
    // A client that sends half a line and goes quiet does not pin its connection
    // thread: after shutdown the server closes it (EOF, not the 10 s read timeout).
    let (mut w2, mut r2) = line_client(server.socket_path());
    w2.write_all(b"{\"cmd\":").unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let path = server.socket_path().to_path_buf();
    server.shutdown();
    assert!(!path.exists());
    let mut rest = String::new();
    assert_eq!(r2.read_line(&mut rest).expect("EOF, not a timeout"), 0);
}

#[test]
fn wait_blocks_that_client_but_stop_goes_through() {
    let dir = tempfile::tempdir().unwrap();
    let (daemon, _server, path) = serve_unix(dir.path());
    let p2 = path.clone();
    let waiter = std::thread::spawn(move || send(&p2, &WireRequest::grasp_object("banana", true)).unwrap());
    // Until the grasp is released the waiter has no answer, yet stop is served.
    while daemon.commands().is_empty() {
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(!waiter.is_finished());
    assert!(send(&path, &WireRequest::simple("stop")).unwrap().ok);
    daemon.gate.0.send(()).unwrap();
    let r = waiter.join().unwrap();
    assert_eq!(r.fields["outcome"], "grasped");
    assert_eq!(daemon.commands(), vec![Command::Grasp { object: "banana".into() }, Command::Stop]);
}

#[test]
fn grasp_cli_prints_human_or_json() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(dir.path(), Daemon::new(), None);
    let (out, ok) = grasp_cli(server.socket_path(), "red cup", false, true).unwrap();
    assert!(ok);
    assert_eq!(out, r#"{"ok":true,"id":1,"object":"red cup","state":"queued"}"#);
    let (out, ok) = grasp_cli(server.socket_path(), "pick up the banana", false, false).unwrap();
    assert!(ok);
    assert!(out.starts_with("ok #2") && out.contains("object: banana"), "{out}");
    let (out, ok) = grasp_cli(server.socket_path(), "", false, false).unwrap();
    assert!(!ok && out.contains("empty"), "{out}");
    let e = grasp_cli(&dir.path().join("nothing.sock"), "red cup", false, false).unwrap_err().to_string();
    assert!(e.contains("is graspd running"), "{e}");
}

#[test]
fn stale_socket_is_replaced_but_a_live_one_is_not() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(dir.path(), Daemon::new(), None);
    let path = server.socket_path().to_path_buf();
    let config = ServerConfig {
        socket_path: path.clone(),
        socket_group: None,
        socket_mode: 0o600,
        tcp: None,
        limits: Default::default(),
    };
    let e = ControlServer::start(config.clone(), UtteranceParser::default(), Daemon::new()).err().unwrap().to_string();
    assert!(e.contains("another graspd is listening"), "{e}");
    drop(server);
    // Leave a dead socket file behind, as a crash would.
    drop(std::os::unix::net::UnixListener::bind(&path).unwrap());
    assert!(path.exists());
    let s2 = ControlServer::start(config.clone(), UtteranceParser::default(), Daemon::new()).unwrap();
    assert_eq!(std::fs::metadata(&path).unwrap().permissions().mode() & 0o777, 0o600);
    drop(s2);
    // A regular file in the way is never deleted.
    std::fs::write(&path, "precious").unwrap();
    let e = ControlServer::start(config, UtteranceParser::default(), Daemon::new()).err().unwrap().to_string();
    assert!(e.contains("not a socket"), "{e}");
    assert_eq!(std::fs::read_to_string(&path).unwrap(), "precious");
}

#[test]
fn unknown_group_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let config = ServerConfig {
        socket_path: dir.path().join("c.sock"),
        socket_group: Some("no-such-group-graspd".into()),
        socket_mode: 0o660,
        tcp: None,
        limits: Default::default(),
    };
    let e = ControlServer::start(config, UtteranceParser::default(), Daemon::new()).err().unwrap().to_string();
    assert!(e.contains("no-such-group-graspd") && e.contains("does not exist"), "{e}");
}

#[test]
fn tcp_listener_requires_the_token() {
    let dir = tempfile::tempdir().unwrap();
    let daemon = Daemon::new();
    let token = "s3cret-token-0123456789";
    let server = start(dir.path(), daemon.clone(), Some(token.into()));
    let addr = server.tcp_addr().unwrap();
    assert!(addr.ip().is_loopback());
    let r = send_tcp(addr, &WireRequest::simple("stop")).unwrap();
    assert_eq!((r.ok, r.error.as_deref()), (false, Some("missing or wrong token")));
    let r =
        send_tcp(addr, &WireRequest { token: Some("wrong-token-0123456789".into()), ..WireRequest::simple("stop") })
            .unwrap();
    assert!(!r.ok);
    assert!(daemon.commands().is_empty(), "nothing without the token reached the daemon");
    let r = send_tcp(addr, &WireRequest { token: Some(token.into()), ..WireRequest::grasp_object("banana", false) })
        .unwrap();
    assert!(r.ok, "{r:?}");
    assert_eq!(daemon.commands(), vec![Command::Grasp { object: "banana".into() }]);
    // The Unix socket needs no token.
    assert!(send(server.socket_path(), &WireRequest::simple("status")).unwrap().ok);
}

#[test]
fn channel_handler_serves_a_daemon_loop() {
    let dir = tempfile::tempdir().unwrap();
    let (handler, rx) = ChannelHandler::new(8);
    let server = start(dir.path(), Arc::new(handler), None);
    let daemon = std::thread::spawn(move || {
        let mut n = 0;
        while let Ok(env) = rx.recv() {
            n += 1;
            let _ = env.reply.send(Response::ok(Some(n)).with("cmd", env.request.command.name()));
        }
        n
    });
    for i in 1..=3 {
        let r = send(server.socket_path(), &WireRequest::simple("status")).unwrap();
        assert_eq!(r.id, Some(i));
    }
    drop(server); // drops the handler, which closes the channel
    assert_eq!(daemon.join().unwrap(), 3);
}

#[test]
fn server_from_settings_reads_the_token_file() {
    let dir = tempfile::tempdir().unwrap();
    let token = dir.path().join("token");
    std::fs::write(&token, "tok-0123456789abcdef\n").unwrap();
    let settings: graspd::command::CommandSettings = toml::from_str(&format!(
        "socket_path = \"{}\"\nsocket_mode = \"0600\"\ntcp_listen = \"127.0.0.1:0\"\ntcp_token_file = \"{}\"\nobjects = [\"red cup\"]\nstrict_objects = true\n",
        dir.path().join("c.sock").display(),
        token.display()
    ))
    .unwrap();
    assert!(settings.validate().is_empty(), "{:?}", settings.validate());
    let daemon = Daemon::new();
    let server = ControlServer::from_settings(&settings, daemon.clone()).unwrap();
    let addr = server.tcp_addr().unwrap();
    let r = send_tcp(
        addr,
        &WireRequest { token: Some("tok-0123456789abcdef".into()), ..WireRequest::grasp_object("red cpu", false) },
    )
    .unwrap();
    assert_eq!(r.fields["object"], "red cup");
    let r = send(server.socket_path(), &WireRequest::grasp_object("banana", false)).unwrap();
    assert!(!r.ok && r.error.unwrap().contains("not in the configured vocabulary"));
    std::fs::write(&token, "short\n").unwrap();
    let e = ControlServer::from_settings(&settings, daemon).err().unwrap().to_string();
    assert!(e.contains("at least 16"), "{e}");
}
