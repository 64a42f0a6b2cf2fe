//! Injected faults: what the client and the grasp sequence do on each.

use super::common;

use std::time::Duration;

use common::*;
use graspd::arm::kortex::fake::FakeFault;
use graspd::arm::kortex::proto::{ErrorCodes, SubErrorCodes};
use graspd::arm::kortex::uids;
use graspd::arm::motion::{run_grasp, GraspTarget};
use graspd::arm::{ArmControl, ArmError, ArmMotion, ArmSettings, ArmState, KortexClient, KortexError};
use graspd::geometry::{Base, Pose, Tool};

fn grasp() -> GraspTarget {
    GraspTarget { tool_pose: Pose::top_down(0.5, 0.0, 0.05, 0.3), opening_m: 0.03 }
}

/// Index of the first frame with `uid`, panicking with the sequence otherwise.
fn position_of(frames: &[graspd::arm::kortex::RecordedFrame], uid: u32) -> usize {
    frames
        .iter()
        .position(|f| f.uid() == uid)
        .unwrap_or_else(|| panic!("no {} in {:?}", uids::uid_name(uid), call_sequence(frames, 0)))
}

#[test]
fn action_abort_fails_the_grasp_and_sends_stop() {
    let fake = fast_fake();
    let settings = settings_for(&fake);
    let mut arm = client(&fake);
    fake.inject(FakeFault::AbortNextMove { sub_code: SubErrorCodes::ControlOutsideWorkspace });
    let err = run_grasp(&mut arm, &grasp(), &settings).unwrap_err();
    let ArmError::StepFailed { step, description, source, stop_outcome } = &err else { panic!("{err}") };
    assert_eq!((*step, description.as_str(), stop_outcome.as_str()), (2, "pre-grasp", "sent"));
    match source.as_ref() {
        ArmError::Aborted { sub_code, reason, .. } => {
            assert_eq!(*sub_code, SubErrorCodes::ControlOutsideWorkspace as u32);
            assert_eq!(reason, "CONTROL_OUTSIDE_WORKSPACE");
        }
        other => panic!("{other}"),
    }
    assert!(err.to_string().contains("CONTROL_OUTSIDE_WORKSPACE"), "{err}");
    let frames = fake.frames();
    let exec = position_of(&frames, uids::EXECUTE_ACTION);
    let stop = position_of(&frames, uids::STOP);
    assert!(stop > exec);
    assert_eq!(count_uid(&frames, uids::EXECUTE_ACTION), 1, "no move after the abort");
    assert!(frames[stop..].iter().all(|f| !uids::is_motion_uid(f.uid())));
    assert!(!fake.is_moving());
}

#[test]
fn motion_timeout_sends_stop_and_leaves_the_arm_stopped() {
    let fake = fast_fake();
    let settings = ArmSettings { move_timeout_s: 0.4, ..settings_for(&fake) };
    let mut arm = client(&fake);
    fake.inject(FakeFault::StallNextMove);
    let err = run_grasp(&mut arm, &grasp(), &settings).unwrap_err();
    let ArmError::StepFailed { source, stop_outcome, .. } = &err else { panic!("{err}") };
    assert!(matches!(source.as_ref(), ArmError::MotionTimeout { .. }), "{source}");
    assert_eq!(stop_outcome, "sent");
    assert_eq!(count_uid(&fake.frames(), uids::STOP), 1);
    assert!(!fake.is_moving(), "the stalled motion was stopped");
    // The unsubscribe after the timeout went out too.
    assert_eq!(count_uid(&fake.frames(), uids::UNSUBSCRIBE), 1);
}

#[test]
fn dropped_connection_reconnects_with_a_new_session_and_replays_nothing() {
    let fake = fast_fake();
    let settings = settings_for(&fake);
    let mut arm = client(&fake);
    let first_session = arm.session_id().unwrap();
    fake.inject(FakeFault::DropConnectionOnNextMove);
    let err = run_grasp(&mut arm, &grasp(), &settings).unwrap_err();
    let ArmError::StepFailed { step, source, stop_outcome, .. } = &err else { panic!("{err}") };
    assert_eq!(*step, 2);
    assert!(matches!(source.as_ref(), ArmError::Kortex(KortexError::ConnectionLost { .. })), "{source}");
    assert_eq!(stop_outcome, "sent", "Stop went out on the new connection");
    let second_session = arm.session_id().unwrap();
    assert_ne!(first_session, second_session);
    assert_eq!(arm.connections_opened(), 2);
    assert_eq!(fake.sessions_created(), 2);

    // Later calls work on the new session.
    let pose = arm.measured_pose().unwrap();
    assert!(pose.is_finite());
    let frames = fake.frames();
    let second = call_sequence(&frames, 1);
    assert_eq!(&second[..3], ["CreateSession", "Stop", "GetMeasuredCartesianPose"], "{second:?}");
    assert!(
        frames.iter().filter(|f| f.connection == 1).all(|f| !uids::is_motion_uid(f.uid())),
        "motion replayed: {second:?}"
    );
    assert!(frames
        .iter()
        .filter(|f| f.connection == 1 && f.uid() != uids::CREATE_SESSION)
        .all(|f| f.session_id() == second_session));
    assert_eq!(count_uid(&frames, uids::EXECUTE_ACTION), 1);
}

#[test]
fn server_error_reply_is_typed_and_stops_the_arm() {
    let fake = fast_fake();
    let settings = settings_for(&fake);
    let mut arm = client(&fake);
    fake.inject(FakeFault::ErrorReply {
        uid: uids::EXECUTE_ACTION,
        code: ErrorCodes::ErrorDevice,
        sub_code: SubErrorCodes::RobotInFault,
        text: "robot in fault".into(),
    });
    let err = run_grasp(&mut arm, &grasp(), &settings).unwrap_err();
    let ArmError::StepFailed { source, .. } = &err else { panic!("{err}") };
    match source.as_ref() {
        ArmError::Kortex(KortexError::Server { call, code, sub_code, text, code_name, sub_name }) => {
            assert_eq!((*call, *code, *sub_code, text.as_str()), ("ExecuteAction", 3, 22, "robot in fault"));
            assert_eq!((code_name.as_str(), sub_name.as_str()), ("ERROR_DEVICE", "ROBOT_IN_FAULT"));
        }
        other => panic!("{other}"),
    }
    assert_eq!(count_uid(&fake.frames(), uids::STOP), 1);
}

#[test]
fn emergency_stop_faults_the_arm_until_cleared() {
    let fake = fast_fake();
    let settings = settings_for(&fake);
    let mut arm = client(&fake);
    arm.emergency_stop().unwrap();
    assert_eq!(arm.arm_state().unwrap(), ArmState::InFault);
    let target = Pose::<Base, Tool>::top_down(0.5, 0.0, 0.3, 0.0);
    let err = arm.move_to_pose(&target, &settings.speed(), settings.move_timeout()).unwrap_err();
    assert!(matches!(&err, ArmError::Kortex(e) if e.is_sub_code(SubErrorCodes::RobotInFault)), "{err}");
    ArmControl::clear_faults(&arm).unwrap();
    assert_eq!(arm.arm_state().unwrap(), ArmState::ServoingReady);
    arm.move_to_pose(&target, &settings.speed(), settings.move_timeout()).unwrap();
}

#[test]
fn missing_reply_times_out_per_call_and_the_link_stays_usable() {
    let fake = fast_fake();
    let cfg = graspd::arm::KortexConfig {
        call_timeout: Duration::from_millis(300),
        ..settings_for(&fake).kortex_config(&creds())
    };
    let arm = KortexClient::connect(cfg).unwrap();
    fake.inject(FakeFault::NoReply { uid: uids::GET_ARM_STATE });
    let err = arm.get_arm_state().unwrap_err();
    assert!(matches!(err, KortexError::Timeout { call: "GetArmState", timeout_ms: 300 }), "{err}");
    assert!(arm.get_arm_state().is_ok());
    // A reply that is late but within the timeout is fine.
    fake.inject(FakeFault::DelayReply { uid: uids::GET_ARM_STATE, delay: Duration::from_millis(50) });
    assert!(arm.get_arm_state().is_ok());
    assert_eq!(arm.connections_opened(), 1);
}

#[test]
fn malformed_reply_drops_the_link_reads_retry_and_motion_does_not() {
    let fake = fast_fake();
    let arm = client(&fake);
    // A read: the garbage drops the link, the read is re-sent on a new session.
    fake.inject(FakeFault::MalformedReply { uid: uids::GET_MEASURED_CARTESIAN_POSE });
    assert!(arm.get_measured_cartesian_pose().is_ok());
    assert_eq!(arm.connections_opened(), 2);
    assert_eq!(count_uid(&fake.frames(), uids::GET_MEASURED_CARTESIAN_POSE), 2);
    // A motion command: the caller gets the error, nothing is re-sent.
    fake.inject(FakeFault::MalformedReply { uid: uids::EXECUTE_ACTION });
    let pose = graspd::arm::kortex::proto::base::Pose { x: 0.5, z: 0.3, theta_x: 180.0, ..Default::default() };
    let err = arm.reach_pose(&pose, None).unwrap_err();
    assert!(matches!(err, KortexError::ConnectionLost { .. }), "{err}");
    assert!(err.to_string().contains("bad frame magic"), "{err}");
    assert_eq!(count_uid(&fake.frames(), uids::EXECUTE_ACTION), 1);
    assert!(arm.get_arm_state().is_ok());
    assert_eq!(arm.connections_opened(), 3);
}

#[test]
fn wrong_credentials_and_unknown_calls_get_typed_errors() {
    let fake = fast_fake();
    let mut cfg = settings_for(&fake).kortex_config(&creds());
    cfg.password = "wrong".into();
    let err = KortexClient::connect(cfg).err().expect("bad password refused");
    assert!(err.is_sub_code(SubErrorCodes::InvalidPassword), "{err}");

    let arm = client(&fake);
    let err = arm.call_raw(0x2002a, Vec::new(), Duration::from_secs(2)).unwrap_err();
    assert!(err.is_sub_code(SubErrorCodes::UnsupportedMethod), "{err}");
    let err = arm.find_joint_action("Dance").unwrap_err();
    assert!(
        matches!(&err, KortexError::ActionNotFound { available, .. } if available.contains(&"Home".to_string())),
        "{err}"
    );
}

#[test]
fn connect_to_a_closed_port_fails_with_a_clear_error() {
    let fake = fast_fake();
    let port = fake.addr().port();
    drop(fake);
    let mut cfg =
        graspd::arm::ArmSettings { address: "127.0.0.1".into(), port, ..Default::default() }.kortex_config(&creds());
    cfg.connect_timeout = Duration::from_millis(500);
    let err = KortexClient::connect(cfg).err().expect("nothing listens");
    assert!(err.to_string().contains("cannot connect"), "{err}");
}

#[test]
fn gripper_that_never_settles_times_out_and_stops() {
    // 0.05 of the stroke per second: far too slow for a 0.3 s gripper timeout.
    let fake = fake_with(graspd::arm::kortex::FakeArmConfig { gripper_speed_per_s: 0.05, ..Default::default() });
    let settings = ArmSettings { gripper_timeout_s: 0.3, ..settings_for(&fake) };
    let mut arm = client(&fake);
    let err = run_grasp(&mut arm, &grasp(), &settings).unwrap_err();
    let ArmError::StepFailed { step, source, stop_outcome, .. } = &err else { panic!("{err}") };
    assert_eq!(*step, 1, "the opening step");
    assert!(matches!(source.as_ref(), ArmError::MotionTimeout { .. }), "{source}");
    assert_eq!(stop_outcome, "sent");
    let frames = fake.frames();
    assert_eq!(count_uid(&frames, uids::EXECUTE_ACTION), 0, "no arm move after the gripper failed");
    assert_eq!(count_uid(&frames, uids::STOP), 1);
}

#[test]
fn a_failed_stop_is_reported_not_hidden() {
    let fake = fast_fake();
    let settings = ArmSettings { call_timeout_ms: 800, ..settings_for(&fake) };
    let mut arm = KortexClient::connect(settings.kortex_config(&creds())).unwrap();
    fake.inject(FakeFault::AbortNextMove { sub_code: SubErrorCodes::ControlManualStop });
    fake.inject(FakeFault::NoReply { uid: uids::STOP });
    let err = run_grasp(&mut arm, &grasp(), &settings).unwrap_err();
    let ArmError::StepFailed { stop_outcome, .. } = &err else { panic!("{err}") };
    assert!(stop_outcome.starts_with("failed") && stop_outcome.contains("Stop"), "{stop_outcome}");
    assert!(err.to_string().contains("stop failed"), "{err}");
}

#[test]
fn idle_drop_reads_recover_and_motion_is_never_sent_twice() {
    let fake = fast_fake();
    let settings = settings_for(&fake);
    let mut arm = client(&fake);
    // Reads recover whether or not the client has noticed the drop yet.
    fake.drop_all_connections();
    assert!(arm.get_arm_state().is_ok());
    assert_eq!(arm.connections_opened(), 2);
    // A move right after a drop either fails (nothing re-sent) or runs once on
    // the new session; it is never sent twice.
    fake.drop_all_connections();
    let target = Pose::<Base, Tool>::top_down(0.5, 0.0, 0.3, 0.0);
    let _ = arm.move_to_pose(&target, &settings.speed(), settings.move_timeout());
    assert!(count_uid(&fake.frames(), uids::EXECUTE_ACTION) <= 1);
}
