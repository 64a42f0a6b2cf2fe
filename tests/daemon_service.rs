//! The daemon end to end against the fake Kortex arm on loopback: recorded
//! frames, a scripted model (so these run without libtorch too), the shipped
//! cell's geometry and arm settings, the real Kortex client and control socket.

use super::common;

use std::sync::Arc;
use std::time::{Duration, Instant};

use graspd::arm::kortex::fake::{FakeArmConfig, FakeKortexServer};
use graspd::arm::kortex::uids;
use graspd::arm::{DryRunArm, KortexClient};
use graspd::command::{BusyPolicy, CommandHandler, CommandSettings};
use graspd::daemon::pipeline::{Outcome, Stage};
use graspd::daemon::service::{DaemonHandle, Pipeline};
use graspd::model::ModelError;

use common::{answer, client, config, grasp, perception, request};

fn fake_arm(time_scale: f64) -> FakeKortexServer {
    FakeKortexServer::start_local(FakeArmConfig {
        time_scale,
        gripper_object_at: Some(common::OBJECT_AT),
        ..Default::default()
    })
    .unwrap()
}

#[test]
fn a_gripper_that_closes_on_nothing_is_a_missed_grasp_and_retry_tries_once_more() {
    for (policy, queries) in
        [(graspd::arm::settings::MissedGraspPolicy::Report, 1), (graspd::arm::settings::MissedGraspPolicy::Retry, 2)]
    {
        let cfg = config();
        // No object between the fingers: they close fully.
        let server = FakeKortexServer::start_local(FakeArmConfig { time_scale: 0.02, ..Default::default() }).unwrap();
        let mut arm = cfg.arm.clone();
        arm.missed_grasp = policy;
        let p = Pipeline::start(
            perception(&cfg, vec![answer(208.0, 208.0, 40.0), answer(208.0, 208.0, 40.0)]),
            Box::new(client(&cfg, &server)),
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
        // Report: one try; retry: a second perception and grasp. Each miss lets go in place.
        let closes = server.frames().iter().filter(|f| f.uid() == uids::SEND_GRIPPER_COMMAND).count();
        assert_eq!(closes, 3 * queries, "{policy:?}: open + close + release per try");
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
    let p = common::live_pipeline(&cfg, &server, perception(&cfg, vec![answer(208.0, 208.0, 40.0)]));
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
        perception(
            &cfg,
            vec![
                Err(ModelError::BoxDecode("degenerate box".into())),
                answer(208.0, 208.0, 40.0),
                answer(208.0, 208.0, 400.0),
                // Far outside its own box (150..260 px): turn 2 aimed at something else.
                answer(380.0, 380.0, 40.0),
            ],
        ),
        Box::new(client(&cfg, &server)),
        cfg.arm.clone(),
        None,
        BusyPolicy::Queue,
        None,
    )
    .unwrap();
    let ids: Vec<u64> = (0..4).map(|_| grasp(&p.handle, "cup", false).id.unwrap()).collect();
    let recs: Vec<_> = ids.iter().map(|id| p.handle.wait_for(*id, Duration::from_secs(20)).unwrap()).collect();
    assert_eq!((recs[0].outcome, recs[0].stage), (Outcome::Refused, Some(Stage::Model)));
    assert_eq!((recs[1].outcome, recs[1].stage), (Outcome::Refused, Some(Stage::Safety)));
    assert!(recs[1].reason.as_ref().unwrap().contains("workspace"), "{:?}", recs[1].reason);
    // 400 working px ≈ 0.2 m: wider than the 2F-85 opens.
    assert_eq!(recs[2].outcome, Outcome::Refused, "{:?}", recs[2].reason);
    // Refused by the model check, before geometry and the envelope see it.
    assert_eq!((recs[3].outcome, recs[3].stage), (Outcome::Refused, Some(Stage::Model)), "{:?}", recs[3].reason);
    assert!(recs[3].reason.as_ref().unwrap().contains("outside the box"), "{:?}", recs[3].reason);
    assert!(server.motion_frames().is_empty(), "a refused command sent motion");
    p.shutdown();
}

/// The kind check refuses a box that looks like another kind before any pose is planned (the
/// arm stays still), lets a box of the named kind through to the grasp, and a check that cannot
/// answer fails the command rather than passing it.
#[test]
fn the_kind_check_refuses_a_box_of_another_kind_and_the_arm_stays_still() {
    use graspd::model::kind_check::{FakeKindClassifier, KindCheck, KindManifest, VerifyCase, FORMAT};
    let cfg = config();
    let server = fake_arm(0.02);
    let manifest = KindManifest {
        format: FORMAT.into(),
        kinds: ["ball", "cup", "none"].iter().map(|s| s.to_string()).collect(),
        colours: vec![],
        none: "none".into(),
        margin: 0.15,
        module: "unused.pt".into(),
        verify: vec![VerifyCase { bbox: [0, 0, 9, 9], probabilities: vec![0.3, 0.3, 0.4] }],
    };
    // "ball" on a box that looks like a cup; then a cup that looks like a cup; then no answer.
    let fake = FakeKindClassifier { answers: vec![vec![0.03, 0.95, 0.02], vec![0.01, 0.98, 0.01]].into() };
    let mut perception = perception(&cfg, (0..3).map(|_| answer(208.0, 208.0, 40.0)).collect());
    perception.kind_check = Some(KindCheck::new(manifest, Box::new(fake), 0.1));
    let p = common::live_pipeline(&cfg, &server, perception);
    let r = grasp(&p.handle, "ball", true);
    let rec = &r.fields["result"];
    assert_eq!((rec["outcome"].as_str(), rec["stage"].as_str()), (Some("refused"), Some("model")), "{rec}");
    let why = rec["reason"].as_str().unwrap();
    assert!(why.contains("looks like a cup (p 0.95), not a ball (p 0.03"), "{why}");
    assert_eq!(rec["kind_check"]["seen"], "cup", "{rec}");
    assert!(rec["pose"].is_null() && server.motion_frames().is_empty(), "a refused command planned or sent motion");
    let r = grasp(&p.handle, "red cup", true);
    assert_eq!(r.fields["result"]["outcome"], "succeeded", "{}", r.to_human());
    assert_eq!(r.fields["result"]["kind_check"]["passed"], true);
    let moved = server.motion_frames().len();
    let r = grasp(&p.handle, "cup", true);
    let rec = &r.fields["result"];
    assert_eq!(rec["outcome"], "failed", "{rec}");
    assert!(rec["reason"].as_str().unwrap().contains("the kind check failed"), "{rec}");
    assert_eq!(server.motion_frames().len(), moved, "a failed kind check sent motion");
    p.shutdown();
}

#[test]
fn busy_is_refused_with_the_running_id_and_stop_stops_at_once() {
    let cfg = config();
    let server = fake_arm(1.0); // real-time moves: the grasp takes seconds
    let p = common::live_pipeline(
        &cfg,
        &server,
        perception(&cfg, vec![answer(208.0, 208.0, 40.0), answer(208.0, 208.0, 40.0)]),
    );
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
        Box::new(DryRunArm::new(Some(client(&cfg, &server)))),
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
    let p = common::dry_run_pipeline(&cfg, perception(&cfg, vec![answer(208.0, 208.0, 40.0)]));
    let dir = tempfile::tempdir().unwrap();
    let settings = CommandSettings {
        socket_path: dir.path().join("control.sock"),
        objects: cfg.commands.objects.clone(),
        ..Default::default()
    };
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

/// `service::run` over stages built from fakes in one call (recorded frames, the scripted
/// model, the fake arm's motion and control sessions, the control socket), driven as an
/// operator would: a grasp, a stop while the arm moves, then the shutdown signal (no
/// process signal). The stop reaches the arm on the control session, the daemon returns
/// cleanly, READY comes before STOPPING, and the sessions and the socket are closed.
#[test]
fn run_serves_a_grasp_and_a_stop_and_returns_on_the_shutdown_signal() {
    use graspd::daemon::notify::Notifier;
    use graspd::daemon::service::{run, CommandSource, Shutdown, Stages};
    use std::os::unix::net::UnixDatagram;

    let cfg = config();
    let server = fake_arm(1.0); // real-time moves: the stop lands mid-grasp
    let dir = tempfile::tempdir().unwrap();
    let systemd = UnixDatagram::bind(dir.path().join("notify")).unwrap();
    let settings = CommandSettings {
        socket_path: dir.path().join("control.sock"),
        objects: cfg.commands.objects.clone(),
        ..Default::default()
    };
    let socket = settings.socket_path.clone();
    let stages = Stages {
        // The first answer goes to run's warm-up query.
        perception: perception(&cfg, vec![answer(208.0, 208.0, 40.0), answer(208.0, 208.0, 40.0)]),
        motion: Box::new(client(&cfg, &server)),
        control: Some(Arc::new(client(&cfg, &server))),
        arm: cfg.arm.clone(),
        busy_policy: BusyPolicy::Reject,
        records: Some(dir.path().join("out")),
        commands: vec![CommandSource::control_socket(settings)],
        notifier: Arc::new(Notifier::to_socket(dir.path().join("notify").as_os_str()).unwrap()),
        remote: None,
    };
    let shutdown = Shutdown::new();
    let daemon = {
        let shutdown = shutdown.clone();
        std::thread::spawn(move || run(stages, &shutdown))
    };
    let t = Instant::now();
    while !socket.exists() {
        assert!(t.elapsed() < Duration::from_secs(20) && !daemon.is_finished(), "run did not open its socket");
        std::thread::sleep(Duration::from_millis(5));
    }
    let cli = |text: &str| -> serde_json::Value {
        let (out, _) = graspd::command::socket::grasp_cli(&socket, text, false, true).unwrap();
        serde_json::from_str(&out).unwrap()
    };

    let r = cli("pick up the cup");
    assert_eq!(r["ok"], true, "{r}");
    let id = r["id"].as_u64().unwrap();
    let t = Instant::now();
    while !server.is_moving() {
        assert!(t.elapsed() < Duration::from_secs(20), "the arm never started moving: {}", cli("last"));
        std::thread::sleep(Duration::from_millis(5));
    }
    let t0 = Instant::now();
    let stop = cli("stop");
    assert_eq!((stop["ok"].as_bool(), stop["arm"].as_str()), (Some(true), Some("Stop sent")), "{stop}");
    let stops = server.frames().iter().filter(|f| f.uid() == uids::STOP && f.at >= t0).count();
    assert!(stops >= 1, "no Stop reached the arm");
    assert!(!server.is_moving(), "the arm still moves after stop");
    let t = Instant::now();
    let last = loop {
        let last = cli("last");
        if last["id"] == id {
            break last;
        }
        assert!(t.elapsed() < Duration::from_secs(10), "the grasp did not end after stop: {last}");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(last["result"]["outcome"], "stopped", "{last}");
    let moves = server.motion_frames().len();

    let t = Instant::now();
    shutdown.trigger();
    daemon.join().unwrap().expect("run returned an error");
    eprintln!("run: returned {:.0} ms after the shutdown signal", t.elapsed().as_secs_f64() * 1e3);
    assert!(t.elapsed() < Duration::from_secs(4), "shutdown took {:?}", t.elapsed());
    assert_eq!(server.motion_frames().len(), moves, "motion after the stop");
    assert!(!socket.exists(), "socket left behind");
    // Both sessions (motion and control) closed on the way out.
    assert_eq!(server.sessions_created(), 2);
    assert_eq!(server.frames().iter().filter(|f| f.uid() == uids::CLOSE_SESSION).count(), 2);
    let rec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join(format!("out/grasp-{id}.json"))).unwrap())
            .unwrap();
    assert_eq!(rec["outcome"], "stopped", "{rec}");

    systemd.set_nonblocking(true).unwrap();
    let mut said = Vec::new();
    let mut buf = [0u8; 4096];
    while let Ok(n) = systemd.recv(&mut buf) {
        said.push(String::from_utf8_lossy(&buf[..n]).into_owned());
    }
    let at = |prefix: &str| {
        said.iter().position(|m| m.starts_with(prefix)).unwrap_or_else(|| panic!("no {prefix} in {said:?}"))
    };
    assert!(at("STATUS=starting: model warm-up query") < at("READY=1"), "{said:?}");
    assert!(at("READY=1") < at(&format!("STATUS=grasping \"cup\" (#{id})")), "{said:?}");
    assert!(at(&format!("STATUS=ready: #{id} \"cup\" stopped")) < at("STOPPING=1"), "{said:?}");
}

/// The stop path holds any [`graspd::arm::ArmControl`]: a dry-run motion link with a fake
/// control link still gets its Stop, from `stop` and again from the shutdown.
#[test]
fn stop_and_shutdown_go_to_the_control_link() {
    use graspd::arm::{ArmControl, ArmError, ArmState};
    use graspd::geometry::{Base, Pose, Tool};
    use std::sync::atomic::{AtomicUsize, Ordering};

    #[derive(Default)]
    struct Counting(AtomicUsize);
    impl ArmControl for Counting {
        fn stop_now(&self, _: Duration) -> Result<(), ArmError> {
            self.0.fetch_add(1, Ordering::SeqCst);
            Ok(())
        }
        fn emergency_stop(&self) -> Result<(), ArmError> {
            Ok(())
        }
        fn clear_faults(&self) -> Result<(), ArmError> {
            Ok(())
        }
        fn measured_pose(&self) -> Result<Pose<Base, Tool>, ArmError> {
            Ok(Pose::top_down(0.45, 0.0, 0.22, 0.0))
        }
        fn measured_gripper(&self) -> Result<Option<f64>, ArmError> {
            Ok(None)
        }
        fn arm_state(&self) -> Result<ArmState, ArmError> {
            Ok(ArmState::ServoingReady)
        }
    }

    let cfg = config();
    let control = Arc::new(Counting::default());
    let p = Pipeline::start(
        perception(&cfg, vec![]),
        Box::new(DryRunArm::<KortexClient>::new(None)),
        cfg.arm.clone(),
        Some(control.clone()),
        BusyPolicy::Reject,
        None,
    )
    .unwrap();
    let r = plain(&p.handle, graspd::command::Command::Stop);
    assert_eq!((r.ok, r.fields["arm"].as_str()), (true, Some("Stop sent")), "{}", r.to_human());
    assert_eq!(control.0.load(Ordering::SeqCst), 1);
    p.shutdown();
    assert_eq!(control.0.load(Ordering::SeqCst), 2, "shutdown sends Stop too");
}

/// A package whose weights exceed `[model] memory_budget_mb` is refused with the figure
/// before any arm session opens: the fake arm's port never sees a connection.
#[test]
fn a_model_over_its_memory_budget_is_refused_before_the_arm_session_opens() {
    use graspd::daemon::notify::Notifier;
    let dir = tempfile::tempdir().unwrap();
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    listener.set_nonblocking(true).unwrap();
    let path = common::cell_config(dir.path(), listener.local_addr().unwrap().port(), false);
    let mut cfg = graspd::config::Config::load(&path).unwrap();

    // Within budget: the check passes and counts every file of the package.
    let files: u64 = ["encode_images.pt", "embed_tokens.pt", "decoder.pt", "tokenizer.json"]
        .iter()
        .map(|f| std::fs::metadata(cfg.model.package.join(f)).unwrap().len())
        .sum();
    cfg.model.memory_budget_mb = Some(files as f64 / 1048576.0 + 1.0);
    assert_eq!(cfg.model.check_memory_budget().unwrap(), files);

    cfg.model.memory_budget_mb = Some(1.0);
    let err = match graspd::daemon::service::build(&cfg, Arc::new(Notifier::disabled())) {
        Ok(_) => panic!("a {files}-byte package was accepted under a 1 MiB budget"),
        Err(e) => e.to_string(),
    };
    let need = format!("{:.1} MiB", files as f64 / 1048576.0);
    assert!(err.contains("memory_budget_mb = 1 MiB") && err.contains(&need), "{err}");
    match listener.accept() {
        Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
        other => panic!("the arm's port saw a connection: {other:?}"),
    }
}
