//! Grasp sequence, dry run, envelope and `graspd arm` commands against the fake arm over loopback.

use super::common;

use common::*;
use graspd::arm::cli::{run_arm_command, ArmCommand};
use graspd::arm::kortex::fake::FakeArmConfig;
use graspd::arm::kortex::proto::base;
use graspd::arm::kortex::uids;
use graspd::arm::motion::{move_checked, plan_grasp, run_grasp, GraspTarget};
use graspd::arm::{ArmError, DryRunArm, KortexClient, PlannedMotion};
use graspd::geometry::{Base, Pose, Tool};
use prost::Message;

/// A top-down grasp at (x, y, z) with geometry's wrist yaw −60° (an opening direction of
/// 120°, folded), 40 mm wide.
fn grasp_at(x: f64, y: f64, z: f64) -> GraspTarget {
    GraspTarget { tool_pose: Pose::top_down(x, y, z, (-60f64).to_radians()), opening_m: 0.04 }
}

fn grasp() -> GraspTarget {
    grasp_at(0.5, 0.1, 0.03)
}

fn reach_pose_of(f: &graspd::arm::kortex::RecordedFrame) -> (base::Pose, base::CartesianSpeed) {
    let a = base::Action::decode(&f.frame.payload[..]).expect("ExecuteAction payload is an Action");
    let Some(base::action::ActionParameters::ReachPose(cp)) = a.action_parameters else {
        panic!("not reach_pose: {a:?}")
    };
    let Some(base::CartesianTrajectoryConstraint {
        r#type: Some(base::cartesian_trajectory_constraint::Type::Speed(s)),
    }) = cp.constraint
    else {
        panic!("no speed constraint")
    };
    (cp.target_pose.expect("target pose"), s)
}

fn close(a: f32, b: f64) -> bool {
    (f64::from(a) - b).abs() < 1e-4
}

#[test]
fn full_grasp_sends_the_exact_frame_sequence() {
    let fake = fake_with(FakeArmConfig { time_scale: 0.02, gripper_object_at: Some(0.55), ..FakeArmConfig::default() });
    let settings = settings_for(&fake);
    let mut arm = client(&fake);
    let report = run_grasp(&mut arm, &grasp(), &settings).expect("grasp succeeds on the fake");
    assert_eq!(report.steps_done, 6);
    let closed = report.closed_position.expect("closing measured");
    assert!((closed - 0.55).abs() < 0.01, "fingers stopped on the object at {closed}");
    arm.close();

    let frames = fake.frames();
    let seq = call_sequence(&frames, 0);
    let move_calls = ["OnNotificationActionTopic", "ExecuteAction", "Unsubscribe"];
    let mut want = vec!["CreateSession", "SendGripperCommand", "GetMeasuredGripperMovement"];
    want.extend(move_calls); // pre-grasp
    want.extend(move_calls); // descend
    want.extend(["SendGripperCommand", "GetMeasuredGripperMovement"]);
    want.extend(move_calls); // lift
    want.extend([
        "ReadAllActions",
        "OnNotificationActionTopic",
        "ExecuteActionFromReference",
        "Unsubscribe",
        "CloseSession",
    ]);
    assert_eq!(seq, want);

    // Every request after CreateSession carries the session the fake assigned.
    let session = frames.iter().find(|f| f.uid() != uids::CREATE_SESSION).unwrap().session_id();
    assert_ne!(session, 0);
    assert!(frames.iter().skip(1).all(|f| f.session_id() == session));

    // Poses: metres, degrees, top-down (180, 0, geometry's yaw), configured speeds.
    let moves: Vec<_> = frames.iter().filter(|f| f.uid() == uids::EXECUTE_ACTION).map(reach_pose_of).collect();
    assert_eq!(moves.len(), 3);
    for ((pose, speed), z) in moves.iter().zip([0.13, 0.03, 0.18]) {
        assert!(close(pose.x, 0.5) && close(pose.y, 0.1) && close(pose.z, z), "{pose:?}");
        assert!(close(pose.theta_x, 180.0) && close(pose.theta_y, 0.0) && close(pose.theta_z, -60.0), "{pose:?}");
        assert!(close(speed.translation, 0.10) && close(speed.orientation, 30.0), "{speed:?}");
    }

    // Gripper: open to 0.04 + 0.01 margin of 0.085, then fully closed.
    let grips: Vec<f32> = frames
        .iter()
        .filter(|f| f.uid() == uids::SEND_GRIPPER_COMMAND)
        .map(|f| {
            let c = base::GripperCommand::decode(&f.frame.payload[..]).unwrap();
            assert_eq!(c.mode, base::GripperMode::GripperPosition as i32);
            c.gripper.unwrap().finger[0].value
        })
        .collect();
    assert_eq!(grips.len(), 2);
    assert!(close(grips[0], 0.035 / 0.085) && close(grips[1], 1.0), "{grips:?}");

    // Home is looked up by name and run by reference (Home = id 2 on the fake).
    let home = frames.iter().find(|f| f.uid() == uids::EXECUTE_ACTION_FROM_REFERENCE).unwrap();
    assert_eq!(base::ActionHandle::decode(&home.frame.payload[..]).unwrap().identifier, 2);
    let rt = frames.iter().find(|f| f.uid() == uids::READ_ALL_ACTIONS).unwrap();
    assert_eq!(
        base::RequestedActionType::decode(&rt.frame.payload[..]).unwrap().action_type,
        base::ActionType::ReachJointAngles as i32
    );
    let end = fake.pose();
    assert!(close(end.x, 0.457) && close(end.z, 0.434), "arm ended at Home, {end:?}");
}

#[test]
fn dry_run_sends_no_motion_frame() {
    let fake = fast_fake();
    let settings = settings_for(&fake);
    let mut dry = DryRunArm::new(Some(client(&fake)));
    run_grasp(&mut dry, &grasp(), &settings).expect("dry run plans the grasp");
    assert_eq!(dry.plan().len(), 6);
    assert!(matches!(dry.plan()[0], PlannedMotion::Gripper { .. }));
    assert!(matches!(dry.plan()[5], PlannedMotion::Home { .. }));
    // The `graspd arm` path with dry_run set: move and home are recorded, not sent.
    let dry_settings = graspd::arm::ArmSettings { dry_run: true, ..settings.clone() };
    let mut real = dry.into_inner().unwrap();
    let out =
        run_arm_command(&mut real, &ArmCommand::Move(Pose::<Base, Tool>::top_down(0.5, 0.0, 0.2, 0.0)), &dry_settings)
            .unwrap();
    assert!(out.dry_run);
    run_arm_command(&mut real, &ArmCommand::Home, &dry_settings).unwrap();
    run_arm_command(&mut real, &ArmCommand::Close, &dry_settings).unwrap();
    // Reads do go through in a dry run.
    let status = run_arm_command(&mut real, &ArmCommand::Status, &dry_settings).unwrap();
    assert!(status.pose.is_some());
    drop(real);

    let frames = fake.frames();
    assert!(fake.motion_frames().is_empty(), "motion frames sent in dry run: {:?}", call_sequence(&frames, 0));
    assert_eq!(count_uid(&frames, uids::GET_MEASURED_CARTESIAN_POSE), 1);
}

#[test]
fn envelope_refusals_send_nothing() {
    let fake = fast_fake();
    let settings = settings_for(&fake);
    let mut arm = client(&fake);
    fake.clear_frames();
    let cases = [
        grasp_at(1.2, 0.0, 0.1),                   // outside the box
        grasp_at(0.5, 0.0, -0.02),                 // below the table
        GraspTarget { opening_m: 0.2, ..grasp() }, // wider than the gripper
        grasp_at(0.5, 0.0, 0.62),                  // pre-grasp above z_max
        GraspTarget {
            tool_pose: graspd::geometry::KortexPose {
                x: 0.5,
                y: 0.1,
                z: 0.03,
                theta_x: 150.0,
                theta_y: 0.0,
                theta_z: 0.0,
            }
            .to_pose()
            .unwrap(),
            ..grasp()
        }, // not top-down
    ];
    for g in cases {
        let err = run_grasp(&mut arm, &g, &settings).unwrap_err();
        assert!(matches!(err, ArmError::Safety(_)), "{err}");
    }
    let err = move_checked(&mut arm, &Pose::<Base, Tool>::top_down(0.5, 0.0, 0.0, 0.0), &settings).unwrap_err();
    assert!(err.to_string().contains("below the table"), "{err}");
    let err = run_arm_command(&mut arm, &ArmCommand::Gripper(1.5), &settings).unwrap_err();
    assert!(matches!(err, ArmError::InvalidInput(_)), "{err}");
    // Only keep-alives may have gone out meanwhile.
    let sent: Vec<_> = fake.frames().iter().map(|f| f.uid()).filter(|u| *u != uids::KEEP_ALIVE).collect();
    assert!(sent.is_empty(), "frames sent for refused targets: {sent:x?}");
}

#[test]
fn place_sequence_moves_above_place_releases_and_retreats() {
    // Fingers stop on a 40 mm object, as aimed at (closing on nothing would be a miss: no place).
    let fake = fake_with(FakeArmConfig { time_scale: 0.02, gripper_object_at: Some(0.53), ..FakeArmConfig::default() });
    let settings = graspd::arm::ArmSettings {
        place: Some(graspd::arm::PlacePose { x: 0.35, y: -0.3, z: 0.05, yaw_deg: 90.0 }),
        ..settings_for(&fake)
    };
    let plan = plan_grasp(&grasp(), &settings).unwrap();
    assert_eq!(plan.len(), 9);
    let mut arm = client(&fake);
    run_grasp(&mut arm, &grasp(), &settings).unwrap();
    let frames = fake.frames();
    let moves: Vec<_> = frames.iter().filter(|f| f.uid() == uids::EXECUTE_ACTION).map(reach_pose_of).collect();
    assert_eq!(moves.len(), 6);
    let (above, _) = moves[3];
    let (place, _) = moves[4];
    assert!(close(above.z, 0.15) && close(place.z, 0.05) && close(place.theta_z, 90.0), "{above:?} {place:?}");
    assert_eq!(count_uid(&frames, uids::SEND_GRIPPER_COMMAND), 3);
    assert_eq!(count_uid(&frames, uids::EXECUTE_ACTION_FROM_REFERENCE), 0);
}

#[test]
fn arm_commands_work_against_the_fake() {
    let fake = fast_fake();
    let settings = settings_for(&fake);
    let mut arm: KortexClient = client(&fake);
    let status = run_arm_command(&mut arm, &ArmCommand::Status, &settings).unwrap();
    assert_eq!(status.state.as_deref(), Some("ServoingReady"));
    let p = status.pose.unwrap();
    assert!((p[0] - 0.457).abs() < 1e-4 && (p[3] - 90.0).abs() < 1e-3, "{p:?}");
    let json = serde_json::to_value(&status).unwrap();
    assert_eq!(json["command"], "status");

    let out = run_arm_command(&mut arm, &ArmCommand::Close, &settings).unwrap();
    assert!((out.gripper.unwrap() - 1.0).abs() < 0.02);
    let out = run_arm_command(&mut arm, &ArmCommand::Open, &settings).unwrap();
    assert!(out.gripper.unwrap() < 0.02);
    run_arm_command(&mut arm, &ArmCommand::Move(Pose::<Base, Tool>::top_down(0.5, 0.0, 0.25, 0.0)), &settings).unwrap();
    let now = fake.pose();
    assert!(close(now.z, 0.25) && close(now.theta_x, 180.0), "{now:?}");
    run_arm_command(&mut arm, &ArmCommand::Home, &settings).unwrap();
    assert!(close(fake.pose().z, 0.434));
    run_arm_command(&mut arm, &ArmCommand::Stop, &settings).unwrap();
    let out = run_arm_command(&mut arm, &ArmCommand::ClearFaults, &settings).unwrap();
    assert_eq!(out.state.as_deref(), Some("ServoingReady"));
    assert_eq!(count_uid(&fake.frames(), uids::STOP), 1);
}
