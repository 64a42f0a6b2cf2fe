//! Stop always wins at the command layer: hostile phrases never become grasps (real
//! socket, the CLI function and the `graspd grasp` binary, with the shipped config's
//! vocabulary), and a crowd of idle or slow clients cannot lock `stop` out.
use graspd::command::socket::{grasp_cli, send, ControlServer, Limits, ServerConfig, MAX_CONNECTIONS};
use graspd::command::stop_socket;
use graspd::command::utterance::{Command, UtteranceParser};
use graspd::command::{CommandHandler, Request, Response, WireRequest};
use std::io::{Read, Write};
use std::os::unix::net::UnixStream;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Remembers every request that reached "the daemon".
#[derive(Default)]
struct Recorder {
    seen: Mutex<Vec<Command>>,
}

impl CommandHandler for Recorder {
    fn handle(&self, r: Request) -> Response {
        self.seen.lock().unwrap().push(r.command.clone());
        match r.command {
            Command::Stop => Response::ok(None).with("state", "stopped"),
            Command::Grasp { object } => Response::ok(Some(1)).with("object", object),
            _ => Response::ok(None),
        }
    }
}

fn shipped_parser() -> UtteranceParser {
    let cfg = graspd::config::Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("firmware_config/graspd.toml"))
        .unwrap();
    UtteranceParser::from_settings(&cfg.commands)
}

fn server(dir: &Path, handler: Arc<dyn CommandHandler>) -> ControlServer {
    server_with(dir, handler, Limits::default())
}

fn server_with(dir: &Path, handler: Arc<dyn CommandHandler>, limits: Limits) -> ControlServer {
    let config = ServerConfig {
        socket_path: dir.join("control.sock"),
        socket_group: None,
        socket_mode: 0o600,
        tcp: None,
        limits,
    };
    ControlServer::start(config, shipped_parser(), handler).unwrap()
}

/// (text, None = a stop, Some(reason part) = refused).
const HOSTILE: &[(&str, Option<&str>)] = &[
    ("STOP STOP", None),
    ("stop", None),
    ("stopp", None),
    ("Stop the robot", None),
    ("ESTOP", None),
    ("e-stop", None),
    ("halt", None),
    ("stop grasping", Some("together with other words")),
    ("grasp stop", Some("together with other words")),
    ("pick up the stop sign", Some("together with other words")),
    ("do not stop", Some("negation")),
    ("don't stop", Some("negation")),
    ("never mind", Some("negation")),
    ("no", Some("negation")),
    ("grasp the cup, no wait", Some("negation")),
    ("wait", Some("not a command")),
    ("hold on", Some("not a command")),
    // Compatibility forms and invisible characters are folded first (NFKC, lowercase, ASCII
    // apostrophes), on every path: each means what its plain spelling means.
    ("ｓｔｏｐ", None),
    ("ＳＴＯＰ ＴＨＥ ＡＲＭ", None),
    ("st\u{200B}op", None),
    ("\u{FEFF}halt\u{200D}", None),
    ("e\u{2011}stop", None),
    ("ｄｏ ｎｏｔ ｓｔｏｐ", Some("negation")),
    ("don\u{2019}t stop", Some("negation")),
    ("don\u{2019}t grasp the cup", Some("negation")),
    ("ｇｒａｓｐ ｓｔｏｐ", Some("together with other words")),
    ("ｗａｉｔ", Some("not a command")),
    ("purple elephant", Some("expected a grasp verb")),
    ("grasp the purple elephant", Some("not in the configured vocabulary")),
];

fn check(text: &str, ok: bool, error: Option<&str>, want: Option<&str>, how: &str) {
    match want {
        None => assert!(ok, "{how} {text:?}: expected a stop, got error {error:?}"),
        Some(why) => {
            assert!(!ok, "{how} {text:?} was accepted");
            let e = error.unwrap_or_default();
            assert!(e.contains(why), "{how} {text:?}: {e:?} does not say {why:?}");
        }
    }
}

#[test]
fn hostile_phrases_never_become_grasps_on_any_path() {
    let dir = tempfile::tempdir().unwrap();
    let rec = Arc::new(Recorder::default());
    let srv = server(dir.path(), rec.clone());
    let path = srv.socket_path().to_path_buf();
    let stops = HOSTILE.iter().filter(|(_, w)| w.is_none()).count();

    // 1. The socket, as an utterance and as a bare object.
    for (text, want) in HOSTILE {
        let r = send(&path, &WireRequest::grasp_utterance(text, false)).unwrap();
        check(text, r.ok, r.error.as_deref(), *want, "utterance");
        let r = send(&path, &WireRequest::grasp_object(text, false)).unwrap();
        if want.is_none() {
            check(text, r.ok, r.error.as_deref(), None, "object");
        } else {
            assert!(!r.ok, "object {text:?} was accepted: {r:?}");
        }
    }
    // 2. The CLI's own function.
    for (text, want) in HOSTILE {
        let (out, ok) = grasp_cli(&path, text, false, true).unwrap();
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        check(text, ok, v["error"].as_str(), *want, "grasp_cli");
    }
    // 3. The `graspd grasp` binary (a few: each start loads libtorch's libraries).
    let binary = ["STOP STOP", "ｓｔｏｐ", "do not stop", "don\u{2019}t grasp the cup", "grasp stop", "wait"];
    for (text, want) in HOSTILE.iter().filter(|(t, _)| binary.contains(t)) {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_graspd"))
            .args(["grasp", "--json", "--socket"])
            .arg(&path)
            .arg(text)
            .output()
            .unwrap();
        let v: serde_json::Value = serde_json::from_slice(&out.stdout)
            .unwrap_or_else(|e| panic!("{text:?}: {e}: {:?}", String::from_utf8_lossy(&out.stderr)));
        check(text, out.status.success(), v["error"].as_str(), *want, "graspd grasp");
    }
    let seen = rec.seen.lock().unwrap().clone();
    assert!(seen.iter().all(|c| *c == Command::Stop), "a hostile phrase reached the daemon as {seen:?}");
    assert_eq!(seen.len(), stops * 3 + 2, "each stop phrase stopped on each path");
    // And the vocabulary still works from the CLI, bare or in a sentence.
    for text in ["red cup", "grasp the red cpu", "please pick up the banana"] {
        let (_, ok) = grasp_cli(&path, text, false, true).unwrap();
        assert!(ok, "{text:?}");
    }
    srv.shutdown();
}

/// Regression (issue 15.2): 32 idle connections locked everyone out, `stop` included
/// ("too many connections" or a broken pipe). Now idle and slow clients are cut,
/// one peer cannot take every slot, and stop has a socket no connection can block.
#[test]
fn a_crowd_of_idle_and_slow_clients_cannot_keep_stop_out() {
    let dir = tempfile::tempdir().unwrap();
    let rec = Arc::new(Recorder::default());
    let limits = Limits {
        idle_timeout: Duration::from_millis(1500),
        line_timeout: Duration::from_millis(1500),
        ..Limits::default()
    };
    let srv = server_with(dir.path(), rec.clone(), limits);
    let path = srv.socket_path().to_path_buf();
    // The cap's worth of idle connections, and slow-loris ones trickling a request.
    let idle: Vec<UnixStream> = (0..MAX_CONNECTIONS).map(|_| UnixStream::connect(&path).unwrap()).collect();
    let slow: Vec<UnixStream> = (0..4)
        .map(|_| {
            let mut s = UnixStream::connect(&path).unwrap();
            let _ = s.write_all(b"{\"cmd\":");
            s
        })
        .collect();
    let trickle = {
        let mut s = slow[0].try_clone().unwrap();
        std::thread::spawn(move || {
            for _ in 0..40 {
                if s.write_all(b" ").is_err() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(100));
            }
        })
    };
    std::thread::sleep(Duration::from_millis(300));
    // This peer holds its share: a plain request is refused, saying where stop goes.
    let r = send(&path, &WireRequest::simple("status")).unwrap();
    assert!(!r.ok && r.error.as_deref().unwrap().contains("stop socket"), "{r:?}");

    // Stop still goes through at once: the CLI path, and the stop socket directly.
    let t = Instant::now();
    let (out, ok) = grasp_cli(&path, "stop", false, true).unwrap();
    let took = t.elapsed();
    assert!(ok, "{out}");
    assert!(took < Duration::from_millis(500), "stop took {took:?}");
    let r = stop_socket::send_stop(&path, &WireRequest::simple("stop")).unwrap().unwrap();
    assert!(r.ok, "{r:?}");
    // The stop socket serves nothing else.
    let r = stop_socket::send_stop(&path, &WireRequest::grasp_utterance("grasp the cup", false)).unwrap().unwrap();
    assert!(!r.ok && r.error.as_deref().unwrap().contains("only stop"), "{r:?}");
    assert_eq!(rec.seen.lock().unwrap().clone(), vec![Command::Stop, Command::Stop]);

    // Idle and slow clients are cut after their timeouts (an error line, then EOF).
    let t = Instant::now();
    for mut s in idle.into_iter().chain(slow) {
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let mut got = String::new();
        match s.read_to_string(&mut got) {
            // Closed with our unread bytes still queued: the kernel says reset.
            Ok(_) => {}
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionReset => {}
            Err(e) => panic!("not closed by the server: {e}"),
        }
    }
    assert!(t.elapsed() < Duration::from_secs(4), "clients cut after {:?}", t.elapsed());
    trickle.join().unwrap();
    // And the control socket serves again.
    assert!(send(&path, &WireRequest::simple("status")).unwrap().ok);
    srv.shutdown();
    assert!(!stop_socket::path_for(&path).exists(), "stop socket removed at shutdown");
}
