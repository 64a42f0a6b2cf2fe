//! Stop always wins at the command layer: hostile phrases never become grasps (real
//! socket, the CLI function and the `graspd grasp` binary, with the shipped config's
//! vocabulary), and a crowd of idle or slow clients cannot lock `stop` out.
use graspd::command::socket::{grasp_cli, send, ControlServer, ServerConfig};
use graspd::command::utterance::{Command, UtteranceParser};
use graspd::command::{CommandHandler, Request, Response, WireRequest};
use std::path::Path;
use std::sync::{Arc, Mutex};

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
    let cfg = graspd::config::Config::load(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("firmware_config/graspd.toml"),
    )
    .unwrap();
    UtteranceParser::from_settings(&cfg.commands)
}

fn server(dir: &Path, handler: Arc<dyn CommandHandler>) -> ControlServer {
    let config = ServerConfig {
        socket_path: dir.join("control.sock"),
        socket_group: None,
        socket_mode: 0o600,
        tcp: None,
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
    let binary = ["STOP STOP", "do not stop", "grasp stop", "wait"];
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
    assert!(
        seen.iter().all(|c| *c == Command::Stop),
        "a hostile phrase reached the daemon as {seen:?}"
    );
    assert_eq!(seen.len(), stops * 3 + 1, "each stop phrase stopped on each path");
    // And the vocabulary still works from the CLI, bare or in a sentence.
    for text in ["red cup", "grasp the red cpu", "please pick up the banana"] {
        let (_, ok) = grasp_cli(&path, text, false, true).unwrap();
        assert!(ok, "{text:?}");
    }
    srv.shutdown();
}
