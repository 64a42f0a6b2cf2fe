//! `graspd run` as a process: recorded frames, the generated tiny model, the fake
//! Kortex arm on loopback (the same server `graspd fake-arm` runs, here in the
//! test process so its received frames can be asserted on), and `graspd grasp`
//! over the control socket. Plus voice through the daemon, and every arm fault
//! surfacing as a failed result with its reason.
// The process-level tests need the real model; without libtorch their helpers idle.
#![cfg_attr(not(feature = "libtorch"), allow(dead_code))]

use super::common;
#[path = "command/speech.rs"]
mod speech;

use common::cell_config;

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};

use graspd::arm::kortex::fake::{FakeArmConfig, FakeFault, FakeKortexServer};
use graspd::arm::kortex::proto::{ErrorCodes, SubErrorCodes};
use graspd::arm::kortex::uids;
use graspd::command::button::{FakeButton, Key};
use graspd::command::ptt::PushToTalkLoop;
use graspd::command::voice::{read_wav, FakeRecorder, PocketSphinx};
use graspd::command::{BusyPolicy, ButtonSettings, UtteranceParser, Vocabulary};
use graspd::daemon::pipeline::{Outcome, Stage};
use graspd::daemon::service::Pipeline;

/// The fake arm, resting (and returning Home) at the cell's observe pose: top-down,
/// 22 cm above the table, where the wrist camera's calibration and frames were made.
/// On a real Gen3 that is a stored "Observe" action named in `arm.home_action_name`.
fn fake_arm() -> FakeKortexServer {
    let home_pose = common::observe_pose();
    FakeKortexServer::start_local(FakeArmConfig {
        time_scale: 0.02,
        home_pose,
        gripper_object_at: Some(common::OBJECT_AT),
        ..Default::default()
    })
    .unwrap()
}

fn graspd() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_graspd"));
    c.env("OMP_NUM_THREADS", "1").env("RUST_LOG", "info");
    c
}

struct Daemon(Child);

impl Daemon {
    fn start(config: &Path, socket: &Path) -> Daemon {
        let child = graspd().arg("run").arg("--config").arg(config).stderr(Stdio::piped()).spawn().unwrap();
        let d = Daemon(child);
        let t = Instant::now();
        while !socket.exists() {
            assert!(t.elapsed() < Duration::from_secs(60), "graspd run did not open its socket");
            std::thread::sleep(Duration::from_millis(50));
        }
        d
    }

    /// SIGTERM, then the exit status and what it logged.
    fn terminate(mut self) -> (std::process::ExitStatus, String) {
        unsafe { libc::kill(self.0.id() as i32, libc::SIGTERM) };
        let t = Instant::now();
        loop {
            if let Some(st) = self.0.try_wait().unwrap() {
                let mut log = String::new();
                use std::io::Read;
                self.0.stderr.take().unwrap().read_to_string(&mut log).unwrap();
                return (st, log);
            }
            assert!(t.elapsed() < Duration::from_secs(15), "graspd run ignored SIGTERM");
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn client(socket: &Path, text: &str, wait: bool) -> serde_json::Value {
    let mut c = graspd();
    c.arg("grasp").arg(text).arg("--json").arg("--socket").arg(socket);
    if wait {
        c.arg("--wait");
    }
    let out = c.output().unwrap();
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stderr)))
}

#[cfg(feature = "libtorch")]
#[test]
fn run_takes_text_commands_end_to_end() {
    let server = fake_arm();
    let dir = tempfile::tempdir().unwrap();
    let cfg = cell_config(dir.path(), server.addr().port(), false);
    let socket = dir.path().join("control.sock");

    // Doctor first, as a commissioning engineer would.
    let out = graspd().arg("doctor").arg("--config").arg(&cfg).output().unwrap();
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{table}{}", String::from_utf8_lossy(&out.stderr));
    for check in ["config", "camera", "calibration", "model", "arm", "control socket"] {
        assert!(table.lines().any(|l| l.starts_with(check) && l.contains(" ok ")), "{check}:\n{table}");
    }

    let daemon = Daemon::start(&cfg, &socket);
    let r = client(&socket, "pick up the cup", true);
    assert_eq!(r["ok"], true, "{r}");
    let rec = &r["result"];
    assert_eq!(rec["outcome"], "succeeded");
    assert_eq!(rec["object"], "cup");
    for stage in ["frame_ms", "model_ms", "geometry_ms", "arm_ms", "total_ms"] {
        assert!(rec["timings"][stage].as_f64().unwrap() >= 0.0, "{stage}");
    }
    let executes = server.frames().iter().filter(|f| f.uid() == uids::EXECUTE_ACTION).count();
    assert_eq!(executes, 3, "pre-grasp, descend, lift");
    assert!(server.frames().iter().any(|f| f.uid() == uids::EXECUTE_ACTION_FROM_REFERENCE), "Home");

    // Unknown phrasing is refused with a reason; status and last answer.
    let wire = graspd::command::WireRequest::grasp_utterance("make me a sandwich", false);
    let r = graspd::command::socket::send(&socket, &wire).unwrap();
    assert!(!r.ok);
    assert!(r.error.as_deref().unwrap().contains("cannot understand"), "{}", r.to_human());
    assert_eq!(client(&socket, "status", false)["state"], "idle");
    assert_eq!(client(&socket, "last", false)["result"]["outcome"], "succeeded");

    let (status, log) = daemon.terminate();
    assert!(status.success(), "{log}");
    assert!(log.contains("shutting down"), "{log}");
    // A normal shutdown loses no connection and cancels nothing (issue 15.17).
    assert!(!log.contains(" lost") && !log.contains("stop: cancelled"), "{log}");
    assert!(!socket.exists(), "socket left behind");
    // CloseSession on the way out.
    assert!(server.frames().iter().any(|f| f.uid() == uids::CLOSE_SESSION));
}

#[cfg(feature = "libtorch")]
#[test]
fn dry_run_daemon_sends_no_motion_to_the_arm() {
    let server = fake_arm();
    let dir = tempfile::tempdir().unwrap();
    let cfg = cell_config(dir.path(), server.addr().port(), true);
    let socket = dir.path().join("control.sock");
    let daemon = Daemon::start(&cfg, &socket);
    let r = client(&socket, "grasp the cup", true);
    assert_eq!(r["ok"], true, "{r}");
    assert_eq!(r["result"]["dry_run"], true);
    assert_eq!(r["result"]["motions"].as_array().unwrap().len(), 6);
    assert!(dir.path().join(format!("out/grasp-{}.png", r["id"])).exists());
    let (status, _) = daemon.terminate();
    assert!(status.success());
    assert!(server.frames().iter().any(|f| f.uid() == uids::CREATE_SESSION), "the daemon did connect");
    assert!(server.motion_frames().is_empty(), "dry-run sent {} motion frames", server.motion_frames().len());
}

// ---- in-process pipeline: the fault table and voice ---------------------------------

fn pipeline(server: &FakeKortexServer, n: usize, move_timeout_s: f64) -> Pipeline {
    let mut cfg = common::config();
    cfg.arm.move_timeout_s = move_timeout_s;
    let perception = common::perception(&cfg, (0..n).map(|_| common::answer(208.0, 208.0, 40.0)).collect());
    let link = Box::new(common::client(&cfg, server));
    Pipeline::start(
        perception,
        link,
        cfg.arm.clone(),
        Some(Arc::new(common::client(&cfg, server))),
        BusyPolicy::Reject,
        None,
    )
    .unwrap()
}

fn grasp(p: &Pipeline, object: &str) -> u64 {
    let r = common::grasp(&p.handle, object, false);
    r.id.unwrap_or_else(|| panic!("{}", r.to_human()))
}

#[test]
fn every_arm_fault_is_a_failed_result_with_its_reason_and_stops_the_arm() {
    let faults: Vec<(FakeFault, &str)> = vec![
        (FakeFault::AbortNextMove { sub_code: SubErrorCodes::ControlOutsideWorkspace }, "abort"),
        (FakeFault::StallNextMove, "did not finish within"),
        (FakeFault::DropConnectionOnNextMove, "connection"),
        (
            FakeFault::ErrorReply {
                uid: uids::EXECUTE_ACTION,
                code: ErrorCodes::ErrorDevice,
                sub_code: SubErrorCodes::RobotInFault,
                text: "robot in fault".into(),
            },
            "ROBOT_IN_FAULT",
        ),
    ];
    for (fault, want) in faults {
        let server = FakeKortexServer::start_local(FakeArmConfig { time_scale: 0.02, ..Default::default() }).unwrap();
        let p = pipeline(&server, 1, 1.0);
        server.inject(fault.clone());
        let id = grasp(&p, "red cup");
        let rec = p.handle.wait_for(id, Duration::from_secs(20)).expect("no result");
        assert_eq!((rec.outcome, rec.stage), (Outcome::Failed, Some(Stage::Arm)), "{fault:?}: {:?}", rec.reason);
        let reason = rec.reason.clone().unwrap();
        assert!(reason.to_lowercase().contains(&want.to_lowercase()), "{fault:?}: {reason}");
        assert!(server.frames().iter().any(|f| f.uid() == uids::STOP), "{fault:?}: no Stop sent");
        assert!(!server.is_moving(), "{fault:?}: arm left moving");
        p.shutdown();
    }
}

#[test]
fn voice_command_runs_a_grasp() {
    let server = FakeKortexServer::start_local(FakeArmConfig {
        time_scale: 0.02,
        gripper_object_at: Some(common::OBJECT_AT),
        ..Default::default()
    })
    .unwrap();
    let p = pipeline(&server, 1, 5.0);
    let dir = tempfile::tempdir().unwrap();
    let speech = read_wav(&speech::synthesize(dir.path(), "cmd", "pick up the red cup", "en-us", 160)).unwrap().0;
    let mut mic = FakeRecorder::new(vec![speech]);
    let mut button = FakeButton::new(&[(500, Key::Talk, true), (2500, Key::Talk, false)], Duration::from_secs(1));
    let vocab = Vocabulary::new(speech::OBJECTS);
    let mut stt = PocketSphinx::new(Path::new("/usr/share/pocketsphinx/model/en-us"), &vocab, 16000, false)
        .unwrap_or_else(|e| panic!("{e} — run scripts/setup.sh"));
    let parser = UtteranceParser::new(vocab, true);
    let _ =
        PushToTalkLoop { recorder: &mut mic, stt: &mut stt, parser: &parser, handler: &p.handle, min_confidence: 0.5 }
            .run(
                &mut button,
                &ButtonSettings { long_press_ms: 0, ..Default::default() },
                &AtomicBool::new(false),
                |_| {},
            );
    let rec = p.handle.wait_for(1, Duration::from_secs(20)).expect("the spoken command never reached the pipeline");
    assert_eq!(rec.object, "red cup");
    assert_eq!(rec.outcome, Outcome::Succeeded, "{:?}", rec.reason);
    assert!(server.frames().iter().filter(|f| f.uid() == uids::EXECUTE_ACTION).count() >= 3);
    p.shutdown();
}

/// Bring-up as the README describes it: `graspd fake-arm` in one terminal,
/// `graspd arm …` in another.
#[test]
fn arm_cli_against_the_fake_arm_process() {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let listen = format!("127.0.0.1:{port}");
    let mut fake = graspd().args(["fake-arm", "--listen", &listen]).stderr(Stdio::null()).spawn().unwrap();
    let t = Instant::now();
    while std::net::TcpStream::connect(&listen).is_err() {
        assert!(t.elapsed() < Duration::from_secs(10), "fake-arm did not listen");
        std::thread::sleep(Duration::from_millis(20));
    }
    let dir = tempfile::tempdir().unwrap();
    let cfg = cell_config(dir.path(), port, false);
    let arm = |args: &[&str]| {
        let out = graspd().arg("arm").args(args).arg("--json").arg("--config").arg(&cfg).output().unwrap();
        (out.status.success(), String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr))
    };
    for args in [
        &["status"][..],
        &["gripper", "0.5"],
        &["move", "--pose", "0.45,0.05,0.30,180,0,90"],
        &["home"],
        &["stop"],
        &["clear-faults"],
    ] {
        let (ok, out) = arm(args);
        assert!(ok, "{args:?}: {out}");
        assert!(out.trim_start().starts_with('{'), "{args:?}: not JSON: {out}");
        // A normal exit closes the session; that is not a lost connection.
        assert!(!out.contains("lost"), "{args:?} logged a loss on a normal exit: {out}");
    }
    // Outside the workspace: refused before anything is sent.
    let (ok, out) = arm(&["move", "--pose", "1.5,0,0.3,180,0,90"]);
    assert!(!ok && out.contains("workspace"), "{out}");
    let _ = fake.kill();
    let _ = fake.wait();

    // A move the arm aborts: one "move failed" line with the reason once, no grasp step.
    let mut fake =
        graspd().args(["fake-arm", "--listen", &listen, "--fault", "abort:56"]).stderr(Stdio::null()).spawn().unwrap();
    let t = Instant::now();
    while std::net::TcpStream::connect(&listen).is_err() {
        assert!(t.elapsed() < Duration::from_secs(10), "fake-arm did not listen");
        std::thread::sleep(Duration::from_millis(20));
    }
    let (ok, out) = arm(&["move", "--pose", "0.45,0.05,0.30,180,0,90"]);
    assert!(!ok, "{out}");
    assert!(out.contains("move failed") && out.contains("stop sent"), "{out}");
    assert!(!out.contains("grasp step"), "a single move is not a grasp step: {out}");
    assert_eq!(out.matches("CONTROL_OUTSIDE_WORKSPACE").count(), 1, "the reason printed once: {out}");
    let _ = fake.kill();
    let _ = fake.wait();
}

/// Issue 15.3 as the operator meets it: `graspd run` with the arm link stalled
/// mid-move. `stop` and SIGTERM each put Stop on the wire at once, and the
/// daemon exits well inside the unit's TimeoutStopSec=10 (it took 26.8 s).
#[cfg(feature = "libtorch")]
#[test]
fn stop_and_sigterm_beat_a_stalled_link() {
    fn stall(server: &FakeKortexServer, socket: &Path) -> Instant {
        server.inject(FakeFault::StallLinkOnNextMove);
        let r = client(socket, "grasp the cup", false);
        assert_eq!(r["ok"], true, "{r}");
        let t = Instant::now();
        while !server.frames().iter().any(|f| f.uid() == uids::EXECUTE_ACTION) {
            assert!(t.elapsed() < Duration::from_secs(30), "no move started");
            std::thread::sleep(Duration::from_millis(5));
        }
        std::thread::sleep(Duration::from_millis(200));
        Instant::now()
    }
    fn stop_frame_after(server: &FakeKortexServer, t0: Instant) -> Option<Duration> {
        server.frames().iter().find(|f| f.uid() == uids::STOP && f.at >= t0).map(|f| f.at.duration_since(t0))
    }

    // `stop` over the control socket, as `graspd grasp stop` sends it.
    let server = fake_arm();
    let dir = tempfile::tempdir().unwrap();
    let cfg = cell_config(dir.path(), server.addr().port(), false);
    let socket = dir.path().join("control.sock");
    let daemon = Daemon::start(&cfg, &socket);
    let _ = stall(&server, &socket);
    let t0 = Instant::now();
    let (out, _) = graspd::command::socket::grasp_cli(&socket, "stop", false, true).unwrap();
    let answered = t0.elapsed();
    let to_wire = stop_frame_after(&server, t0).expect("no Stop on the wire after stop");
    let last = client(&socket, "last", false);
    eprintln!(
        "stalled link, graspd run: stop -> Stop frame {:.1} ms (answered in {:.0} ms: {out})",
        to_wire.as_secs_f64() * 1e3,
        answered.as_secs_f64() * 1e3
    );
    assert!(to_wire < Duration::from_millis(500), "{to_wire:?}");
    assert!(answered < Duration::from_millis(1500), "{answered:?}");
    assert_eq!(last["result"]["outcome"], "stopped", "{last}");
    drop(daemon);

    // SIGTERM while the link is stalled.
    let server = fake_arm();
    let dir = tempfile::tempdir().unwrap();
    let cfg = cell_config(dir.path(), server.addr().port(), false);
    let socket = dir.path().join("control.sock");
    let mut daemon = Daemon::start(&cfg, &socket);
    let _ = stall(&server, &socket);
    let t0 = Instant::now();
    unsafe { libc::kill(daemon.0.id() as i32, libc::SIGTERM) };
    let status = loop {
        if let Some(st) = daemon.0.try_wait().unwrap() {
            break st;
        }
        assert!(t0.elapsed() < Duration::from_secs(10), "graspd run still up 10 s after SIGTERM");
        std::thread::sleep(Duration::from_millis(5));
    };
    let exited = t0.elapsed();
    let to_wire = stop_frame_after(&server, t0).expect("no Stop on the wire after SIGTERM");
    eprintln!(
        "stalled link, graspd run: SIGTERM -> Stop frame {:.1} ms, exit after {:.0} ms",
        to_wire.as_secs_f64() * 1e3,
        exited.as_secs_f64() * 1e3
    );
    assert!(status.success(), "{status:?}");
    assert!(to_wire < Duration::from_millis(500), "{to_wire:?}");
    assert!(exited < Duration::from_secs(5), "{exited:?}: TimeoutStopSec=10 must be met comfortably");
    let rec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("out/grasp-1.json")).unwrap()).unwrap();
    assert_eq!(rec["outcome"], "stopped", "{rec}");
}

/// The same class of wait in `graspd arm move`: Ctrl-C on a stalled link used to
/// leave the process waiting out its 20 s move timeout (or, killed, the arm moving).
/// Now the signal interrupts the wait and Stop goes out at once.
#[test]
fn ctrl_c_during_graspd_arm_move_stops_at_once() {
    let server = fake_arm();
    let dir = tempfile::tempdir().unwrap();
    let cfg = cell_config(dir.path(), server.addr().port(), false);
    server.inject(FakeFault::StallLinkOnNextMove);
    let mut child = graspd()
        .args(["arm", "move", "--pose", "0.45,0.05,0.30,180,0,90", "--config"])
        .arg(&cfg)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t = Instant::now();
    while !server.frames().iter().any(|f| f.uid() == uids::EXECUTE_ACTION) {
        assert!(t.elapsed() < Duration::from_secs(20), "no move started");
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(200));
    let t0 = Instant::now();
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        assert!(t0.elapsed() < Duration::from_secs(10), "graspd arm move ignored SIGINT");
        std::thread::sleep(Duration::from_millis(5));
    };
    let exited = t0.elapsed();
    let mut log = String::new();
    use std::io::Read;
    child.stderr.take().unwrap().read_to_string(&mut log).unwrap();
    let stop = server.frames().iter().find(|f| f.uid() == uids::STOP && f.at >= t0).map(|f| f.at.duration_since(t0));
    eprintln!("stalled link, graspd arm move: SIGINT -> Stop frame {stop:?}, exit after {exited:?}");
    assert!(!status.success(), "{log}");
    assert!(stop.expect("no Stop after SIGINT") < Duration::from_millis(500), "{log}");
    assert!(exited < Duration::from_secs(3), "{exited:?}: {log}");
    assert!(log.contains("interrupted"), "{log}");
}
