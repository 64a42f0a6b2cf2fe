//! The Base calls graspd makes through [`KortexClient`]: actions (reach_pose, stored
//! actions), the gripper, measured pose and gripper, arm state, stops, clearing faults.

use std::time::Duration;

use super::{KortexClient, KortexError};
use crate::arm::kortex::proto::{base, common};
use crate::arm::kortex::uids;

impl KortexClient {
    /// ExecuteAction: the reply comes as soon as the arm accepts the action.
    pub fn execute_action(&self, action: &base::Action) -> Result<(), KortexError> {
        self.call_empty(uids::EXECUTE_ACTION, action)
    }

    /// Ad-hoc reach_pose action with a Cartesian speed constraint.
    pub fn reach_pose(&self, target: &base::Pose, speed: Option<base::CartesianSpeed>) -> Result<(), KortexError> {
        self.execute_action(&reach_pose_action(target, speed))
    }

    pub fn read_all_actions(&self, action_type: base::ActionType) -> Result<Vec<base::Action>, KortexError> {
        let list: base::ActionList = self.call(
            uids::READ_ALL_ACTIONS,
            &base::RequestedActionType { action_type: action_type as i32 },
            "ActionList",
        )?;
        Ok(list.action_list)
    }

    /// Looks up a stored REACH_JOINT_ANGLES action by name (the examples' way to find "Home").
    pub fn find_joint_action(&self, name: &str) -> Result<base::ActionHandle, KortexError> {
        let actions = self.read_all_actions(base::ActionType::ReachJointAngles)?;
        match actions.iter().find(|a| a.name == name).and_then(|a| a.handle) {
            Some(h) => Ok(h),
            None => Err(KortexError::ActionNotFound {
                name: name.to_owned(),
                kind: "REACH_JOINT_ANGLES",
                available: actions.into_iter().map(|a| a.name).collect(),
            }),
        }
    }

    pub fn execute_action_from_reference(&self, handle: &base::ActionHandle) -> Result<(), KortexError> {
        self.call_empty(uids::EXECUTE_ACTION_FROM_REFERENCE, handle)
    }

    /// Gripper position command, 0 = open … 1 = closed, finger 1 (as the examples).
    pub fn send_gripper_position(&self, position: f64) -> Result<(), KortexError> {
        if !position.is_finite() || !(0.0..=1.0).contains(&position) {
            return Err(KortexError::InvalidArgument(format!("gripper position {position} is outside 0..1")));
        }
        let cmd = base::GripperCommand {
            mode: base::GripperMode::GripperPosition as i32,
            gripper: Some(base::Gripper {
                finger: vec![base::Finger { finger_identifier: 1, value: position as f32 }],
            }),
            duration: 0,
        };
        self.call_empty(uids::SEND_GRIPPER_COMMAND, &cmd)
    }

    pub fn get_measured_cartesian_pose(&self) -> Result<base::Pose, KortexError> {
        self.call(uids::GET_MEASURED_CARTESIAN_POSE, &common::Empty {}, "Pose")
    }

    /// Measured finger position (0..1) in position mode; `None` if no finger is reported.
    pub fn get_measured_gripper_position(&self) -> Result<Option<f32>, KortexError> {
        let g: base::Gripper = self.call(
            uids::GET_MEASURED_GRIPPER_MOVEMENT,
            &base::GripperRequest { mode: base::GripperMode::GripperPosition as i32 },
            "Gripper",
        )?;
        Ok(g.finger.first().map(|f| f.value))
    }

    pub fn get_arm_state(&self) -> Result<base::ArmStateInformation, KortexError> {
        self.call(uids::GET_ARM_STATE, &common::Empty {}, "ArmStateInformation")
    }

    pub fn stop(&self) -> Result<(), KortexError> {
        self.call_empty(uids::STOP, &common::Empty {})
    }

    /// Stop, waiting at most `timeout` for the arm's reply (the frame is on the
    /// wire either way, unless the link is down and cannot be reopened).
    pub fn stop_within(&self, timeout: Duration) -> Result<(), KortexError> {
        self.call_raw(uids::STOP, Vec::new(), timeout).map(|_| ())
    }

    pub fn apply_emergency_stop(&self) -> Result<(), KortexError> {
        self.call_empty(uids::APPLY_EMERGENCY_STOP, &common::Empty {})
    }

    pub fn clear_faults(&self) -> Result<(), KortexError> {
        self.call_empty(uids::CLEAR_FAULTS, &common::Empty {})
    }
}

/// The ad-hoc Action for ExecuteAction(reach_pose).
pub fn reach_pose_action(target: &base::Pose, speed: Option<base::CartesianSpeed>) -> base::Action {
    base::Action {
        name: "graspd reach_pose".into(),
        action_parameters: Some(base::action::ActionParameters::ReachPose(base::ConstrainedPose {
            target_pose: Some(*target),
            constraint: speed.map(|s| base::CartesianTrajectoryConstraint {
                r#type: Some(base::cartesian_trajectory_constraint::Type::Speed(s)),
            }),
        })),
        ..Default::default()
    }
}
