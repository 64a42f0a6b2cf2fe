//! Actions on the simulated arm: a reach_pose or stored action becomes a move over time;
//! a new move pre-empts the one in progress; stops abort it; ACTION_START, ACTION_END and
//! ACTION_ABORT notifications go to every subscriber; the move faults
//! ([`FakeFault::AbortNextMove`] and the like) and the scene's collisions act here.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::thread;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use prost::Message;

use super::fault::take_fault;
use super::gripper::gripper_command;
use super::requests::Reply;
use super::server::{FakeConn, Shared};
use super::state::{current_pose, distance, lerp_pose, tool_pose, Motion};
use super::{lock, FakeFault};
use crate::arm::kortex::codec::KortexFrame;
use crate::arm::kortex::proto::{base, common, ErrorCodes, SubErrorCodes};
use crate::arm::kortex::uids;

fn in_fault(shared: &Shared) -> bool {
    lock(&shared.sim).state == common::ArmState::ArmstateInFault as i32
}

pub(super) fn execute_action(
    a: &base::Action,
    conn: &Arc<FakeConn>,
    shared: &Arc<Shared>,
    after: &mut Option<Box<dyn FnOnce() + Send>>,
) -> Result<Vec<u8>, Reply> {
    match &a.action_parameters {
        Some(base::action::ActionParameters::ReachPose(cp)) => {
            let Some(target) = cp.target_pose else {
                return Err(Reply::Err(
                    ErrorCodes::ErrorDevice,
                    SubErrorCodes::InvalidParam,
                    "reach_pose without target_pose".into(),
                ));
            };
            let speed = match cp.constraint.and_then(|c| c.r#type) {
                Some(base::cartesian_trajectory_constraint::Type::Speed(s)) if s.translation > 0.0 => s.translation,
                Some(base::cartesian_trajectory_constraint::Type::Speed(s)) => {
                    return Err(Reply::Err(
                        ErrorCodes::ErrorDevice,
                        SubErrorCodes::ControlInvalidSpeed,
                        format!("translation speed {}", s.translation),
                    ));
                }
                _ => shared.cfg.default_speed_mps,
            };
            let from = {
                let sim = lock(&shared.sim);
                current_pose(&sim, Instant::now())
            };
            let secs = f64::from(distance(&from, &target) / speed) * shared.cfg.time_scale;
            let handle =
                base::ActionHandle { identifier: 0, action_type: base::ActionType::ReachPose as i32, permission: 0 };
            start_motion(target, Duration::from_secs_f64(secs.max(0.0)), handle, conn, shared, after)
        }
        Some(base::action::ActionParameters::SendGripperCommand(c)) => gripper_command(c, shared),
        _ => Err(Reply::Err(
            ErrorCodes::ErrorDevice,
            SubErrorCodes::UnsupportedAction,
            format!("action {:?} is not simulated", a.name),
        )),
    }
}

fn notify_all(shared: &Shared, event: base::ActionEvent, handle: base::ActionHandle, abort: SubErrorCodes) {
    let since = SystemTime::now().duration_since(UNIX_EPOCH).unwrap_or_default();
    let note = base::ActionNotification {
        action_event: event as i32,
        handle: Some(handle),
        timestamp: Some(common::Timestamp { sec: since.as_secs() as u32, usec: since.subsec_micros() }),
        abort_details: abort as i32,
        ..Default::default()
    };
    let payload = note.encode_to_vec();
    // The arm publishes to every subscriber, whichever session moved it (§6.1).
    for c in lock(&shared.conns).iter() {
        let session = c.session.load(Ordering::SeqCst);
        let handles = lock(&c.action_handles).clone();
        for h in handles {
            c.send(&KortexFrame::notification(session, h, uids::ON_NOTIFICATION_ACTION_TOPIC, payload.clone()));
        }
    }
}

/// Ends the motion in progress with ACTION_ABORT, freezing the pose where it is.
pub(super) fn abort_motion(shared: &Shared, why: SubErrorCodes) {
    let aborted = {
        let mut sim = lock(&shared.sim);
        match sim.motion.take() {
            Some(m) => {
                sim.pose = m.pose_at(Instant::now());
                Some(sim.motion_handle)
            }
            None => None,
        }
    };
    if let Some(h) = aborted {
        notify_all(shared, base::ActionEvent::ActionAbort, h, why);
    }
}

pub(super) fn start_motion(
    target: base::Pose,
    duration: Duration,
    handle: base::ActionHandle,
    conn: &Arc<FakeConn>,
    shared: &Arc<Shared>,
    after: &mut Option<Box<dyn FnOnce() + Send>>,
) -> Result<Vec<u8>, Reply> {
    if in_fault(shared) {
        return Err(Reply::Err(ErrorCodes::ErrorDevice, SubErrorCodes::RobotInFault, "robot in fault".into()));
    }
    // A new action pre-empts the one in progress.
    abort_motion(shared, SubErrorCodes::ControlManualStop);
    let fault = take_fault(shared, |f| {
        matches!(
            f,
            FakeFault::AbortNextMove { .. }
                | FakeFault::DropConnectionOnNextMove
                | FakeFault::StallNextMove
                | FakeFault::StallLinkOnNextMove
        )
    });
    let mut target = target;
    let mut duration = duration;
    let mut collision = None;
    let id = {
        let mut sim = lock(&shared.sim);
        let now = Instant::now();
        let id = sim.next_motion_id;
        sim.next_motion_id += 1;
        let from = current_pose(&sim, now);
        if let Some(world) = &shared.cfg.world {
            let mut w = lock(world);
            let opening = w.opening_at(f64::from(sim.gripper.at(now)));
            // The move ends where a finger meets something, and the arm faults there.
            if let Some((f, what)) = w.on_move(&tool_pose(&from), &tool_pose(&target), opening) {
                log::warn!("fake arm: collision with {what} at {:.0}% of the move", f * 100.0);
                target = lerp_pose(&from, &target, f as f32);
                duration = duration.mul_f64(f);
                collision = Some(what);
            }
        }
        sim.motion = Some(Motion { id, from, to: target, start: now, duration });
        sim.motion_handle = handle;
        id
    };
    let shared = shared.clone();
    let conn = conn.clone();
    // Notifications go out after the reply, from a timer thread.
    *after = Some(Box::new(move || {
        let _ = thread::Builder::new().name("fake-arm-motion".into()).spawn(move || {
            notify_all(&shared, base::ActionEvent::ActionStart, handle, SubErrorCodes::SubErrorNone);
            match fault {
                Some(FakeFault::AbortNextMove { sub_code }) => {
                    thread::sleep(duration / 2);
                    abort_motion(&shared, sub_code);
                    return;
                }
                Some(FakeFault::DropConnectionOnNextMove) => {
                    thread::sleep(duration / 2);
                    log::info!("fake arm: dropping connection {} mid-move (injected)", conn.index);
                    conn.drop_connection();
                    // Like the real arm on connection loss, stop the motion.
                    abort_motion(&shared, SubErrorCodes::DeviceDisconnected);
                    return;
                }
                Some(FakeFault::StallNextMove) => return,
                Some(FakeFault::StallLinkOnNextMove) => {
                    log::info!("fake arm: the link stalls (injected)");
                    shared.silent.store(true, Ordering::SeqCst);
                    return;
                }
                _ => {}
            }
            if collision.is_some() {
                thread::sleep(duration);
                abort_motion(&shared, SubErrorCodes::RobotInFault);
                lock(&shared.sim).state = common::ArmState::ArmstateInFault as i32;
                return;
            }
            thread::sleep(duration);
            let finished = {
                let mut sim = lock(&shared.sim);
                match sim.motion {
                    Some(m) if m.id == id => {
                        sim.pose = m.to;
                        sim.motion = None;
                        true
                    }
                    _ => false, // stopped or pre-empted meanwhile
                }
            };
            if finished {
                notify_all(&shared, base::ActionEvent::ActionEnd, handle, SubErrorCodes::SubErrorNone);
            }
        });
    }));
    Ok(Vec::new())
}
