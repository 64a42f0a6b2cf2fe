//! Session life cycle, keep-alive and notification dispatch against the fake arm.

use super::common;

use std::time::Duration;

use common::*;
use graspd::arm::kortex::codec::FrameType;
use graspd::arm::kortex::proto::base;
use graspd::arm::kortex::uids;

#[test]
fn keep_alive_is_sent_when_idle() {
    let fake = fast_fake();
    let arm = client(&fake);
    let t0 = std::time::Instant::now();
    std::thread::sleep(Duration::from_millis(700));
    let frames = fake.frames();
    let idle = t0.elapsed();
    let keep_alives: Vec<_> = frames.iter().filter(|f| f.uid() == uids::KEEP_ALIVE).collect();
    // One KeepAlive per 150 ms of idleness: several, never a flood.
    let at_most = (idle.as_millis() / 150) as usize + 1;
    assert!(keep_alives.len() >= 2 && keep_alives.len() <= at_most, "{} keep-alives in {idle:?}", keep_alives.len());
    let session = arm.session_id().unwrap();
    for k in &keep_alives {
        assert_eq!(k.session_id(), session);
        assert!(k.frame.payload.is_empty(), "KeepAlive has no payload");
        assert_eq!(k.frame.frame_type(), Some(FrameType::Request));
    }
    // Keep-alives are spaced by the idle period, not sent back to back.
    for w in keep_alives.windows(2) {
        // (≥ 150 ms when sent; allow for delivery jitter on a loaded machine.)
        assert!(w[1].at.duration_since(w[0].at) >= Duration::from_millis(100));
    }
}

#[test]
fn close_sends_close_session_and_later_calls_fail() {
    let fake = fast_fake();
    let arm = client(&fake);
    arm.close();
    let frames = fake.frames();
    assert_eq!(uids::uid_name(frames.last().unwrap().uid()), "CloseSession");
    assert!(matches!(arm.get_arm_state(), Err(graspd::arm::KortexError::Closed)));
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(fake.frames().len(), frames.len(), "nothing is sent after close");
}

#[test]
fn message_ids_increase_and_requests_carry_the_session() {
    let fake = fast_fake();
    let arm = client(&fake);
    for _ in 0..5 {
        arm.get_arm_state().unwrap();
    }
    let frames = fake.frames();
    assert_eq!(frames[0].uid(), uids::CREATE_SESSION);
    assert_eq!(frames[0].frame.message_info.message_id, 1, "first request has id 1");
    assert_eq!(frames[0].session_id(), 0, "no session before CreateSession");
    let ids: Vec<u16> = frames.iter().map(|f| f.frame.message_info.message_id).collect();
    assert!(ids.windows(2).all(|w| w[1] == w[0].wrapping_add(1)), "{ids:?}");
}

#[test]
fn action_notifications_reach_the_subscriber() {
    let fake = fast_fake();
    let arm = client(&fake);
    let sub = arm.subscribe_action_topic().unwrap();
    let target = base::Pose { x: 0.5, y: 0.0, z: 0.3, theta_x: 180.0, theta_y: 0.0, theta_z: 0.0 };
    arm.reach_pose(&target, Some(base::CartesianSpeed { translation: 0.2, orientation: 30.0 })).unwrap();
    let first = sub.recv_timeout(Duration::from_secs(5)).unwrap();
    assert_eq!(first.action_event, base::ActionEvent::ActionStart as i32);
    let second = sub.recv_timeout(Duration::from_secs(5)).unwrap();
    assert_eq!(second.action_event, base::ActionEvent::ActionEnd as i32);
    assert_eq!(second.handle.unwrap().action_type, base::ActionType::ReachPose as i32);
    arm.unsubscribe(&sub).unwrap();
    // After unsubscribing, the next move's notifications are not routed to us.
    arm.reach_pose(&base::Pose { z: 0.25, ..target }, None).unwrap();
    assert!(matches!(
        sub.recv_timeout(Duration::from_millis(300)),
        Err(graspd::arm::KortexError::SubscriptionEnded { .. })
    ));
    let uns = fake.frames().into_iter().find(|f| f.uid() == uids::UNSUBSCRIBE).unwrap();
    assert_eq!(
        uns.frame.payload,
        graspd::arm::kortex::proto::common::NotificationHandle { identifier: sub.handle() }.encode_to_vec()
    );
}

use prost::Message;

#[test]
fn fake_arm_entry_point_serves_and_applies_flag_faults() {
    use graspd::arm::cli::run_fake_arm;
    use graspd::arm::kortex::fake::{FakeArmConfig, FakeFault};
    use graspd::arm::{ArmError, ArmMotion};
    use graspd::geometry::{Base, Pose, Tool};
    // Find a free loopback port, then serve on it from a thread (it never returns).
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let faults: Vec<FakeFault> = vec!["abort:56".parse().unwrap()];
    std::thread::spawn(move || {
        let cfg = FakeArmConfig { time_scale: 0.02, ..FakeArmConfig::default() };
        let _ = run_fake_arm(&format!("127.0.0.1:{port}"), cfg, &faults);
    });
    let settings = graspd::arm::ArmSettings { address: "127.0.0.1".into(), port, ..Default::default() };
    let mut arm = (0..50)
        .find_map(|_| {
            std::thread::sleep(Duration::from_millis(20));
            graspd::arm::connect(&settings, &creds()).ok()
        })
        .expect("fake-arm entry point accepts a session");
    let target = Pose::<Base, Tool>::top_down(0.5, 0.0, 0.3, 0.0);
    let err = arm.move_to_pose(&target, &settings.speed(), Duration::from_secs(5)).unwrap_err();
    assert!(matches!(err, ArmError::Aborted { sub_code: 56, .. }), "{err}");
    arm.move_to_pose(&target, &settings.speed(), Duration::from_secs(5)).unwrap();
}
