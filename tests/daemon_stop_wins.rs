//! Stop always wins in the daemon, and its records tell the truth: a stalled arm
//! link does not hold up `stop` or shutdown, a connection lost mid-sequence ends
//! the grasp (it never goes on on a new session), and `grasp-N.json` is the final
//! record with every step, every motion and the whole time.
//!
//! In-process pipeline: recorded frames, a scripted model, the fake Kortex arm on
//! loopback (its received frames carry their arrival time).
use super::common;

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};

use graspd::arm::kortex::fake::{FakeArmConfig, FakeFault, FakeKortexServer, RecordedFrame};
use graspd::arm::kortex::uids;
use graspd::arm::ArmMotion;
use graspd::command::{BusyPolicy, Command};
use graspd::daemon::pipeline::{Interlock, MotionKind, Outcome, Stage};
use graspd::daemon::service::Pipeline;
use graspd::geometry::{Base, Pose, Tool};

/// A fake arm; `holding`: an object between the fingers (a gripper that closes on nothing
/// is a missed grasp).
fn fake(gripper_speed_per_s: f32, holding: bool) -> FakeKortexServer {
    FakeKortexServer::start_local(FakeArmConfig {
        time_scale: 0.02,
        gripper_speed_per_s,
        gripper_object_at: holding.then_some(common::OBJECT_AT),
        ..Default::default()
    })
    .unwrap()
}

/// A live pipeline: motion session + stop session on `server`, writing to `out`.
fn pipeline(server: &FakeKortexServer, n: usize, out: Option<std::path::PathBuf>) -> Pipeline {
    let cfg = common::config();
    let perception = common::perception(&cfg, (0..n).map(|_| common::answer(208.0, 208.0, 40.0)).collect());
    let link = Box::new(common::client(&cfg, server));
    let stop_link = Arc::new(common::client(&cfg, server));
    Pipeline::start(perception, link, cfg.arm.clone(), Some(stop_link), BusyPolicy::Reject, out).unwrap()
}

fn wait_until(what: &str, limit: Duration, mut f: impl FnMut() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(t.elapsed() < limit, "{what} did not happen within {limit:?}");
        std::thread::sleep(Duration::from_millis(1));
    }
}

fn first_after(frames: &[RecordedFrame], uid: u32, t0: Instant) -> Option<&RecordedFrame> {
    frames.iter().find(|f| f.uid() == uid && f.at >= t0)
}

/// Regression (issue 15.3): with the link stalled, a grasp waited out its 20 s move
/// timeout, then 3 s for Unsubscribe and 3 s for Stop; `stop` and shutdown waited too.
#[test]
fn stop_and_shutdown_interrupt_a_stalled_link_at_once() {
    let server = fake(1.5, true);
    let p = pipeline(&server, 1, None);
    server.inject(FakeFault::StallLinkOnNextMove);
    let id = common::grasp(&p.handle, "cup", false).id.unwrap();
    wait_until("the stalled move", Duration::from_secs(10), || {
        server.frames().iter().any(|f| f.uid() == uids::EXECUTE_ACTION)
    });
    std::thread::sleep(Duration::from_millis(100));

    let t0 = Instant::now();
    let r = common::request(&p.handle, Command::Stop, false);
    let replied = t0.elapsed();
    let rec = p.handle.wait_for(id, Duration::from_secs(3)).expect("the grasp did not end after stop");
    let ended = t0.elapsed();
    let frames = server.frames();
    let stop = first_after(&frames, uids::STOP, t0).expect("no Stop on the wire");
    let to_wire = stop.at.duration_since(t0);
    eprintln!(
        "stalled link: stop -> Stop frame {:.1} ms, reply {:.0} ms, grasp ended {:.0} ms",
        to_wire.as_secs_f64() * 1e3,
        replied.as_secs_f64() * 1e3,
        ended.as_secs_f64() * 1e3
    );
    assert!(to_wire < Duration::from_millis(500), "Stop reached the wire after {to_wire:?}");
    // The stalled arm never acknowledges; `stop` says so instead of hanging.
    assert!(!r.ok && r.error.as_deref().unwrap().contains("did not acknowledge"), "{}", r.to_human());
    assert!(replied < Duration::from_millis(1500), "stop answered after {replied:?}");
    assert_eq!((rec.outcome, rec.stage), (Outcome::Stopped, Some(Stage::Arm)), "{:?}", rec.reason);
    assert!(rec.reason.as_deref().unwrap().contains("interrupted"), "{:?}", rec.reason);
    assert!(ended < Duration::from_millis(1500), "the grasp ended {ended:?} after stop");
    // Nothing moved after the stall: the one ExecuteAction, no Unsubscribe waited for.
    assert_eq!(frames.iter().filter(|f| f.uid() == uids::EXECUTE_ACTION).count(), 1);

    let t1 = Instant::now();
    p.shutdown();
    let down = t1.elapsed();
    eprintln!("stalled link: shutdown took {:.0} ms", down.as_secs_f64() * 1e3);
    assert!(down < Duration::from_secs(4), "shutdown took {down:?}");
}

/// Regression (issue 15.4): a connection lost during the gripper close was absorbed:
/// the client re-read the gripper on a new session and the grasp went on ("succeeded").
#[test]
fn a_connection_lost_mid_sequence_fails_the_grasp_and_nothing_moves_on_a_new_session() {
    let server = Arc::new(fake(0.01, false)); // the close takes ~2 s; the link drops during it
    let p = pipeline(&server, 1, None);
    let watcher = {
        let server = server.clone();
        std::thread::spawn(move || {
            // The second gripper command is the close: cut the link while it runs.
            let grippers = || server.frames().iter().filter(|f| f.uid() == uids::SEND_GRIPPER_COMMAND).count();
            wait_until("the gripper close", Duration::from_secs(20), || grippers() >= 2);
            std::thread::sleep(Duration::from_millis(200));
            let dropped_at = Instant::now();
            server.drop_all_connections();
            dropped_at
        })
    };
    let id = common::grasp(&p.handle, "cup", false).id.unwrap();
    let rec = p.handle.wait_for(id, Duration::from_secs(30)).expect("no result");
    let dropped_at = watcher.join().unwrap();
    assert_eq!((rec.outcome, rec.stage), (Outcome::Failed, Some(Stage::Arm)), "{:?}", rec.reason);
    let reason = rec.reason.clone().unwrap();
    assert!(reason.contains("close gripper") && reason.contains("connection"), "{reason}");
    assert!(reason.contains("stop sent"), "{reason}");
    assert_eq!(rec.steps_done, 3, "open, pre-grasp and descend ran");
    let kinds: Vec<_> = rec.motions.iter().map(|m| (&m.motion, m.sent)).collect();
    assert_eq!(kinds.len(), 4, "{kinds:?}");
    assert!(
        matches!(kinds[3], (MotionKind::Gripper { closed_fraction }, true) if *closed_fraction == 1.0),
        "{kinds:?}"
    );
    let frames = server.frames();
    let after: Vec<_> = frames
        .iter()
        .filter(|f| f.at > dropped_at && uids::is_motion_uid(f.uid()))
        .map(|f| uids::uid_name(f.uid()))
        .collect();
    assert!(after.is_empty(), "motion after the loss: {after:?}");
    assert!(first_after(&frames, uids::STOP, dropped_at).is_some(), "no Stop after the loss");
    p.shutdown();
}

/// Regression (issue 15.5/15.6): grasp-N.json was written after perception and never
/// again ("refused", no motions, total_ms 0 for a grasp that succeeded); steps_done was
/// 0 after a failure; total_ms left out the frame and model time.
#[test]
fn the_json_record_is_the_final_one() {
    let server = fake(1.5, true);
    let dir = tempfile::tempdir().unwrap();
    let p = pipeline(&server, 2, Some(dir.path().to_path_buf()));
    let read = |id: u64| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(dir.path().join(format!("grasp-{id}.json"))).unwrap()).unwrap()
    };

    let id = common::grasp(&p.handle, "cup", false).id.unwrap();
    let rec = p.handle.wait_for(id, Duration::from_secs(30)).unwrap();
    assert_eq!(rec.outcome, Outcome::Succeeded, "{:?}", rec.reason);
    let v = read(id);
    assert_eq!(v["outcome"], "succeeded");
    assert_eq!(v["steps_done"], 6);
    let motions = v["motions"].as_array().unwrap();
    assert_eq!(motions.len(), 6);
    assert!(motions.iter().all(|m| m["sent"] == true), "{motions:?}");
    assert!(
        (motions[1]["target"]["theta_x_deg"].as_f64().unwrap().abs() - 180.0).abs() < 1e-6,
        "degrees: {}",
        motions[1]
    );
    assert!(v["pose"]["tool_pose"]["theta_x_deg"].is_number() && v["pose"]["kortex_pose"].is_null());
    // The descend goes to the tool pose geometry computed, wrist yaw included (the arm no
    // longer re-derives the yaw from the opening direction).
    for k in ["x_m", "y_m", "z_m", "theta_x_deg", "theta_y_deg", "theta_z_deg"] {
        let (sent, planned) = (motions[2]["target"][k].as_f64().unwrap(), v["pose"]["tool_pose"][k].as_f64().unwrap());
        assert!((sent - planned).abs() < 1e-9, "{k}: descend {} vs geometry {}", motions[2], v["pose"]["tool_pose"]);
    }
    let t = &v["timings"];
    let parts: f64 = ["frame_ms", "model_ms", "geometry_ms", "arm_ms"].iter().map(|k| t[k].as_f64().unwrap()).sum();
    assert!(t["total_ms"].as_f64().unwrap() >= parts, "total {} < its parts {parts}", t["total_ms"]);
    assert!(t["arm_ms"].as_f64().unwrap() > 0.0);

    // A failure after steps ran: the pre-grasp is aborted; the gripper had opened.
    server.inject(FakeFault::AbortNextMove {
        sub_code: graspd::arm::kortex::proto::SubErrorCodes::ControlOutsideWorkspace,
    });
    let id = common::grasp(&p.handle, "cup", false).id.unwrap();
    p.handle.wait_for(id, Duration::from_secs(30)).unwrap();
    let v = read(id);
    assert_eq!((v["outcome"].as_str(), v["steps_done"].as_u64()), (Some("failed"), Some(1)), "{v}");
    assert_eq!(v["motions"].as_array().unwrap().len(), 2);

    // Refused before any motion (the scripted model has no more answers): still written.
    let id = common::grasp(&p.handle, "cup", false).id.unwrap();
    p.handle.wait_for(id, Duration::from_secs(30)).unwrap();
    let v = read(id);
    assert_eq!(v["outcome"], "refused", "{v}");
    assert!(v["motions"].as_array().unwrap().is_empty());
    p.shutdown();
}

/// A motion command that never reached the arm is recorded, but not as sent.
#[test]
fn a_command_that_never_left_is_not_recorded_as_sent() {
    let server = fake(1.5, true);
    let cfg = common::config();
    let mut client = common::client(&cfg, &server);
    client.begin_sequence();
    server.drop_all_connections();
    wait_until("the client to see the loss", Duration::from_secs(5), || client.session_id().is_none());
    let stopped = AtomicBool::new(false);
    let mut lock = Interlock { arm: &mut client, stopped: &stopped, sent: Vec::new() };
    let target = Pose::<Base, Tool>::top_down(0.5, 0.0, 0.3, 0.0);
    assert!(lock.move_to_pose(&target, &cfg.arm.speed(), Duration::from_secs(1)).is_err());
    assert_eq!(lock.sent.len(), 1);
    assert!(!lock.sent[0].sent, "{:?}", lock.sent);
    assert!(server.motion_frames().is_empty());
}

/// The other side of 15.4: a link that dropped while the daemon was idle is reopened
/// before the next grasp's first step, and that grasp runs.
#[test]
fn a_link_lost_between_commands_is_reopened_before_the_next_sequence() {
    let server = fake(1.5, true);
    let p = pipeline(&server, 1, None);
    server.drop_all_connections();
    std::thread::sleep(Duration::from_millis(300));
    let id = common::grasp(&p.handle, "cup", false).id.unwrap();
    let rec = p.handle.wait_for(id, Duration::from_secs(30)).unwrap();
    assert_eq!(rec.outcome, Outcome::Succeeded, "{:?}", rec.reason);
    assert_eq!(rec.steps_done, 6);
    p.shutdown();
}
