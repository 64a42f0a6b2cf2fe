//! The simulated arm's state: the tool pose, the move in progress (interpolated over
//! time), the stored actions, and the pose arithmetic the moves use.

use std::time::{Duration, Instant};

use super::gripper::GripperMotion;
use crate::arm::kortex::proto::base;

#[derive(Debug, Clone, Copy)]
pub(super) struct Motion {
    pub(super) id: u64,
    pub(super) from: base::Pose,
    pub(super) to: base::Pose,
    pub(super) start: Instant,
    pub(super) duration: Duration,
}

pub(super) fn lerp_pose(a: &base::Pose, b: &base::Pose, t: f32) -> base::Pose {
    let l = |x: f32, y: f32| x + (y - x) * t;
    base::Pose {
        x: l(a.x, b.x),
        y: l(a.y, b.y),
        z: l(a.z, b.z),
        theta_x: l(a.theta_x, b.theta_x),
        theta_y: l(a.theta_y, b.theta_y),
        theta_z: l(a.theta_z, b.theta_z),
    }
}

impl Motion {
    pub(super) fn pose_at(&self, now: Instant) -> base::Pose {
        let t = if self.duration.is_zero() {
            1.0
        } else {
            (now.duration_since(self.start).as_secs_f64() / self.duration.as_secs_f64()).min(1.0) as f32
        };
        lerp_pose(&self.from, &self.to, t)
    }
}

pub(super) struct ArmSim {
    pub(super) pose: base::Pose,
    pub(super) motion: Option<Motion>,
    /// Handle identifier of the action in progress (for notifications).
    pub(super) motion_handle: base::ActionHandle,
    pub(super) gripper: GripperMotion,
    pub(super) state: i32,
    pub(super) next_motion_id: u64,
}

/// Stored actions the fake knows (ids as in Kinova's own simulator).
pub(super) fn stored_actions() -> Vec<base::Action> {
    ["Retract", "Home", "Zero"]
        .iter()
        .enumerate()
        .map(|(i, name)| base::Action {
            handle: Some(base::ActionHandle {
                identifier: i as u32 + 1,
                action_type: base::ActionType::ReachJointAngles as i32,
                permission: 7,
            }),
            name: (*name).to_owned(),
            ..Default::default()
        })
        .collect()
}

pub(super) fn current_pose(sim: &ArmSim, now: Instant) -> base::Pose {
    sim.motion.map(|m| m.pose_at(now)).unwrap_or(sim.pose)
}

pub(super) fn distance(a: &base::Pose, b: &base::Pose) -> f32 {
    ((a.x - b.x).powi(2) + (a.y - b.y).powi(2) + (a.z - b.z).powi(2)).sqrt()
}

/// A Kortex pose as a typed tool pose (the fake's poses are always finite).
pub(super) fn tool_pose(p: &base::Pose) -> crate::geometry::Pose<crate::geometry::Base, crate::geometry::Tool> {
    crate::arm::kortex::pose::from_wire(p).unwrap_or_else(|_| crate::geometry::Pose::identity())
}
