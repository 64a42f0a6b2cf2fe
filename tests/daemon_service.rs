//! The daemon end to end against the fake Kortex arm on loopback: recorded
//! frames, a scripted model (so these run without libtorch too), the shipped
//! cell's geometry and arm settings, the real Kortex client and control socket.

#[path = "daemon/common.rs"]
mod common;

use std::sync::Arc;
use std::time::{Duration, Instant};

use graspd::arm::kortex::fake::{FakeArmConfig, FakeKortexServer};
use graspd::arm::kortex::uids;
use graspd::arm::{DryRunArm, KortexClient};
use graspd::command::{BusyPolicy, CommandHandler, CommandSettings};
use graspd::daemon::pipeline::{ArmLink, Outcome, Stage};
use graspd::daemon::service::{DaemonHandle, Pipeline};
use graspd::model::ModelError;

use common::{answer, client, config, grasp, perception, request};

fn fake_arm(time_scale: f64) -> FakeKortexServer {
    FakeKortexServer::start_local(FakeArmConfig { time_scale, gripper_object_at: Some(common::OBJECT_AT), ..Default::default() }).unwrap()
}

#[test]
fn a_gripper_that_closes_on_nothing_is_a_missed_grasp_and_retry_tries_once_more() {
    for (policy, queries) in [(graspd::arm::settings::MissedGraspPolicy::Report, 1), (graspd::arm::settings::MissedGraspPolicy::Retry, 2)] {
        let cfg = config();
        // No object between the fingers: they close fully.
        let server = FakeKortexServer::start_local(FakeArmConfig { time_scale: 0.02, ..Default::default() }).unwrap();
        let mut arm = cfg.arm.clone();
        arm.missed_grasp = policy;
        let p = Pipeline::start(
            perception(&cfg, vec![answer(208.0, 208.0, 40.0), answer(208.0, 208.0, 40.0)]),
            ArmLink::Live(client(&cfg, &server)),
            arm,
            None,
            BusyPolicy::Reject,
            None,
        )
        .unwrap();
        let r = grasp(&p.handle, "cup", true);
        let rec = &r.fields["result"];
        assert_eq!(rec["outcome"], "missed", "{policy:?}: {}", r.to_human());
        assert!(rec["gripper_opening_m"].as_f64().unwrap() < 0.001, "{rec}");
        assert!(rec["reason"].as_str().unwrap().contains("closed fully"), "{rec}");
        // Report: one close; retry: a second perception and grasp.
        let closes = server.frames().iter().filter(|f| f.uid() == uids::SEND_GRIPPER_COMMAND).count();
        assert_eq!(closes, 2 * queries, "{policy:?}: open + close per try");
        p.shutdown();
    }
}

fn plain(h: &DaemonHandle, command: graspd::command::Command) -> graspd::command::Response {
    request(h, command, false)
}

#[test]
fn live_grasp_runs_the_checked_sequence_on_the_arm() {
    let cfg = config();
    let server = fake_arm(0.02);
    let p = Pipeline::start(
        perception(&cfg, vec![answer(208.0, 208.0, 40.0)]),
        ArmLink::Live(client(&cfg, &server)),
        cfg.arm.clone(),
        Some(Arc::new(client(&cfg, &server))),
        BusyPolicy::Reject,
        None,
    )
    .unwrap();
    let r = grasp(&p.handle, "cup", true);
    assert!(r.ok, "{}", r.to_human());
    let rec = &r.fields["result"];
    assert_eq!(rec["outcome"], "succeeded");
    assert!(rec["frame"]["width"] == 640 && rec["pose"]["width_m"].as_f64().unwrap() > 0.0);
    // Gripper, pre-grasp, descend, close, lift, Home: every motion went to the arm.
    let motions = server.motion_frames();
    assert!(motions.iter().filter(|f| f.uid() == uids::EXECUTE_ACTION).count() >= 3, "{} motion frames", motions.len());
    assert_eq!(rec["motions"].as_array().unwrap().len(), 6);
    let last = plain(&p.handle, graspd::command::Command::Last);
    assert_eq!(last.id, r.id);
    p.shutdown();
}

#[test]
fn bad_model_output_and_unreachable_poses_never_move_the_arm() {
    let mut cfg = config();
    let server = fake_arm(0.02);
    // A workspace that excludes everything the camera sees.
    cfg.arm.workspace.x_max = 0.25;
    let p = Pipeline::start(
        perception(&cfg, vec![Err(ModelError::BoxDecode("degenerate box".into())), answer(208.0, 208.0, 40.0), answer(208.0, 208.0, 400.0)]),
        ArmLink::Live(client(&cfg, &server)),
        cfg.arm.clone(),
        None,
        BusyPolicy::Queue,
        None,
    )
    .unwrap();
    let ids: Vec<u64> = (0..3).map(|_| grasp(&p.handle, "cup", false).id.unwrap()).collect();
    let recs: Vec<_> = ids.iter().map(|id| p.handle.wait_for(*id, Duration::from_secs(20)).unwrap()).collect();
    assert_eq!((recs[0].outcome, recs[0].stage), (Outcome::Refused, Some(Stage::Model)));
    assert_eq!((recs[1].outcome, recs[1].stage), (Outcome::Refused, Some(Stage::Safety)));
    assert!(recs[1].reason.as_ref().unwrap().contains("workspace"), "{:?}", recs[1].reason);
    // 400 working px ≈ 0.2 m: wider than the 2F-85 opens.
    assert_eq!(recs[2].outcome, Outcome::Refused, "{:?}", recs[2].reason);
    assert!(server.motion_frames().is_empty(), "a refused command sent motion");
    p.shutdown();
}

#[test]
fn busy_is_refused_with_the_running_id_and_stop_stops_at_once() {
    let cfg = config();
    let server = fake_arm(1.0); // real-time moves: the grasp takes seconds
    let p = Pipeline::start(
        perception(&cfg, vec![answer(208.0, 208.0, 40.0), answer(208.0, 208.0, 40.0)]),
        ArmLink::Live(client(&cfg, &server)),
        cfg.arm.clone(),
        Some(Arc::new(client(&cfg, &server))),
        BusyPolicy::Reject,
        None,
    )
    .unwrap();
    let first = grasp(&p.handle, "cup", false);
    let id = first.id.unwrap();
    let busy = grasp(&p.handle, "cup", false);
    assert!(!busy.ok && busy.error.as_ref().unwrap().contains("busy"), "{}", busy.to_human());
    assert_eq!(busy.fields["running_id"], id);

    let t = Instant::now();
    while !server.is_moving() {
        assert!(t.elapsed() < Duration::from_secs(10), "the arm never started moving");
        std::thread::sleep(Duration::from_millis(5));
    }
    let stop = plain(&p.handle, graspd::command::Command::Stop);
    assert!(stop.ok, "{}", stop.to_human());
    let rec = p.handle.wait_for(id, Duration::from_secs(10)).unwrap();
    assert_eq!(rec.outcome, Outcome::Stopped, "{:?}", rec.reason);
    assert!(!server.is_moving(), "the arm still moves after stop");
    assert!(server.frames().iter().any(|f| f.uid() == uids::STOP));
    // Nothing moves after the stop: the interlock refused the next step.
    let moves = server.motion_frames().len();
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(server.motion_frames().len(), moves);
    p.shutdown();
}

#[test]
fn dry_run_link_sends_no_motion_frame() {
    let cfg = config();
    let server = fake_arm(0.02);
    let p = Pipeline::start(
        perception(&cfg, vec![answer(208.0, 208.0, 40.0)]),
        ArmLink::DryRun(DryRunArm::new(Some(client(&cfg, &server)))),
        cfg.arm.clone(),
        None,
        BusyPolicy::Reject,
        None,
    )
    .unwrap();
    let r = grasp(&p.handle, "cup", true);
    assert!(r.ok, "{}", r.to_human());
    assert_eq!(r.fields["result"]["dry_run"], true);
    assert_eq!(r.fields["result"]["motions"].as_array().unwrap().len(), 6);
    assert!(server.motion_frames().is_empty(), "dry-run sent {:?}", server.motion_frames().len());
    p.shutdown();
}

#[test]
fn control_socket_reaches_the_daemon() {
    let cfg = config();
    let p = Pipeline::start(
        perception(&cfg, vec![answer(208.0, 208.0, 40.0)]),
        ArmLink::DryRun(DryRunArm::<KortexClient>::new(None)),
        cfg.arm.clone(),
        None,
        BusyPolicy::Reject,
        None,
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let settings = CommandSettings { socket_path: dir.path().join("control.sock"), objects: cfg.commands.objects.clone(), ..Default::default() };
    let handler: Arc<dyn CommandHandler> = Arc::new(p.handle.clone());
    let server = graspd::command::socket::ControlServer::from_settings(&settings, handler).unwrap();
    let (text, ok) = graspd::command::socket::grasp_cli(&settings.socket_path, "pick up the cup", true, true).unwrap();
    assert!(ok, "{text}");
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["result"]["object"], "cup");
    let (status, _) = graspd::command::socket::grasp_cli(&settings.socket_path, "status", false, true).unwrap();
    assert!(status.contains("idle"), "{status}");
    server.shutdown();
    p.shutdown();
}
