//! The simulated gripper: the finger's travel over time, and the gripper command
//! (position mode only; closing stops on a configured object or on the scene's objects).

use std::time::Instant;

use super::lock;
use super::requests::Reply;
use super::server::Shared;
use super::state::{current_pose, tool_pose};
use crate::arm::kortex::proto::{base, ErrorCodes, SubErrorCodes};

#[derive(Debug, Clone, Copy)]
pub(super) struct GripperMotion {
    pub(super) from: f32,
    pub(super) to: f32,
    pub(super) start: Instant,
    pub(super) speed: f32,
}

impl GripperMotion {
    pub(super) fn at(&self, now: Instant) -> f32 {
        let travel = now.duration_since(self.start).as_secs_f32() * self.speed;
        if self.to >= self.from {
            (self.from + travel).min(self.to)
        } else {
            (self.from - travel).max(self.to)
        }
    }
}

pub(super) fn gripper_command(c: &base::GripperCommand, shared: &Shared) -> Result<Vec<u8>, Reply> {
    if c.mode != base::GripperMode::GripperPosition as i32 {
        return Err(Reply::Err(
            ErrorCodes::ErrorDevice,
            SubErrorCodes::UnsupportedOption,
            "the fake gripper only does position mode".into(),
        ));
    }
    let Some(value) = c.gripper.as_ref().and_then(|g| g.finger.first()).map(|f| f.value) else {
        return Err(Reply::Err(
            ErrorCodes::ErrorDevice,
            SubErrorCodes::InvalidParam,
            "gripper command without a finger".into(),
        ));
    };
    if !(0.0..=1.0).contains(&value) {
        return Err(Reply::Err(
            ErrorCodes::ErrorDevice,
            SubErrorCodes::InvalidParam,
            format!("finger position {value} outside 0..1"),
        ));
    }
    let mut sim = lock(&shared.sim);
    let now = Instant::now();
    let from = sim.gripper.at(now);
    let mut to = value;
    if let Some(obj) = shared.cfg.gripper_object_at {
        if to > obj && from <= obj {
            to = obj;
        }
    }
    if let Some(world) = &shared.cfg.world {
        let tool = tool_pose(&current_pose(&sim, now));
        to = lock(world).on_gripper(&tool, f64::from(from), f64::from(to)) as f32;
    }
    let speed = shared.cfg.gripper_speed_per_s / shared.cfg.time_scale.max(1e-6) as f32;
    sim.gripper = GripperMotion { from, to, start: now, speed };
    Ok(Vec::new())
}
