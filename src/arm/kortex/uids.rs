//! Service ids and function uids (kortex-wire.md §3.1, §4). A uid is
//! `service_id << 16 | rpc_id`; never derive one from a list position.

pub const SERVICE_SESSION: u16 = 1;
pub const SERVICE_BASE: u16 = 2;

pub const CREATE_SESSION: u32 = 0x10001;
pub const CLOSE_SESSION: u32 = 0x10002;
pub const KEEP_ALIVE: u32 = 0x10003;

pub const READ_ALL_ACTIONS: u32 = 0x2002c;
pub const EXECUTE_ACTION_FROM_REFERENCE: u32 = 0x2002f;
pub const EXECUTE_ACTION: u32 = 0x20030;
pub const STOP_ACTION: u32 = 0x20032;
pub const UNSUBSCRIBE: u32 = 0x20061;
pub const ON_NOTIFICATION_ACTION_TOPIC: u32 = 0x2006a;
pub const PLAY_CARTESIAN_TRAJECTORY: u32 = 0x2006d;
pub const STOP: u32 = 0x20070;
pub const GET_MEASURED_CARTESIAN_POSE: u32 = 0x20073;
pub const SEND_TWIST_COMMAND: u32 = 0x20079;
pub const PLAY_JOINT_TRAJECTORY: u32 = 0x2007c;
pub const SEND_JOINT_SPEEDS_COMMAND: u32 = 0x20084;
pub const SEND_GRIPPER_COMMAND: u32 = 0x20088;
pub const GET_MEASURED_GRIPPER_MOVEMENT: u32 = 0x20089;
pub const APPLY_EMERGENCY_STOP: u32 = 0x20091;
pub const CLEAR_FAULTS: u32 = 0x20092;
pub const GET_ARM_STATE: u32 = 0x200af;
pub const EXECUTE_WAYPOINT_TRAJECTORY: u32 = 0x200e2;

/// Every uid above, in numeric order (for `graspd fake-arm --help`).
pub const ALL: &[u32] = &[
    CREATE_SESSION,
    CLOSE_SESSION,
    KEEP_ALIVE,
    READ_ALL_ACTIONS,
    EXECUTE_ACTION_FROM_REFERENCE,
    EXECUTE_ACTION,
    STOP_ACTION,
    UNSUBSCRIBE,
    ON_NOTIFICATION_ACTION_TOPIC,
    PLAY_CARTESIAN_TRAJECTORY,
    STOP,
    GET_MEASURED_CARTESIAN_POSE,
    SEND_TWIST_COMMAND,
    PLAY_JOINT_TRAJECTORY,
    SEND_JOINT_SPEEDS_COMMAND,
    SEND_GRIPPER_COMMAND,
    GET_MEASURED_GRIPPER_MOVEMENT,
    APPLY_EMERGENCY_STOP,
    CLEAR_FAULTS,
    GET_ARM_STATE,
    EXECUTE_WAYPOINT_TRAJECTORY,
];

/// Service id part of a function uid.
pub fn service_of(uid: u32) -> u16 {
    ((uid >> 16) & 0x0FFF) as u16
}

/// True for calls that make the arm or gripper move. These are the frames a
/// dry run must never send and a reconnect must never replay.
pub fn is_motion_uid(uid: u32) -> bool {
    matches!(
        uid,
        EXECUTE_ACTION
            | EXECUTE_ACTION_FROM_REFERENCE
            | PLAY_CARTESIAN_TRAJECTORY
            | 0x2006e
            | 0x2006f
            | SEND_TWIST_COMMAND
            | PLAY_JOINT_TRAJECTORY
            | SEND_JOINT_SPEEDS_COMMAND
            | SEND_GRIPPER_COMMAND
            | 0x200c5
            | EXECUTE_WAYPOINT_TRAJECTORY
            | 0x20033 // ResumeAction
    )
}

/// Human-readable name of a uid, for logs and error messages.
pub fn uid_name(uid: u32) -> &'static str {
    match uid {
        CREATE_SESSION => "CreateSession",
        CLOSE_SESSION => "CloseSession",
        KEEP_ALIVE => "KeepAlive",
        READ_ALL_ACTIONS => "ReadAllActions",
        EXECUTE_ACTION_FROM_REFERENCE => "ExecuteActionFromReference",
        EXECUTE_ACTION => "ExecuteAction",
        STOP_ACTION => "StopAction",
        UNSUBSCRIBE => "Unsubscribe",
        ON_NOTIFICATION_ACTION_TOPIC => "OnNotificationActionTopic",
        PLAY_CARTESIAN_TRAJECTORY => "PlayCartesianTrajectory",
        STOP => "Stop",
        GET_MEASURED_CARTESIAN_POSE => "GetMeasuredCartesianPose",
        SEND_TWIST_COMMAND => "SendTwistCommand",
        PLAY_JOINT_TRAJECTORY => "PlayJointTrajectory",
        SEND_JOINT_SPEEDS_COMMAND => "SendJointSpeedsCommand",
        SEND_GRIPPER_COMMAND => "SendGripperCommand",
        GET_MEASURED_GRIPPER_MOVEMENT => "GetMeasuredGripperMovement",
        APPLY_EMERGENCY_STOP => "ApplyEmergencyStop",
        CLEAR_FAULTS => "ClearFaults",
        GET_ARM_STATE => "GetArmState",
        EXECUTE_WAYPOINT_TRAJECTORY => "ExecuteWaypointTrajectory",
        _ => "unknown",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn service_ids_come_from_the_top_bits() {
        assert_eq!(service_of(CREATE_SESSION), SERVICE_SESSION);
        assert_eq!(service_of(EXECUTE_ACTION), SERVICE_BASE);
        assert_eq!(service_of(0x170001), 23);
    }

    #[test]
    fn all_lists_every_named_uid_in_order() {
        assert!(ALL.windows(2).all(|w| w[0] < w[1]));
        assert!(ALL.iter().all(|u| uid_name(*u) != "unknown"));
    }

    #[test]
    fn motion_uids_are_classified() {
        assert!(is_motion_uid(EXECUTE_ACTION));
        assert!(is_motion_uid(EXECUTE_ACTION_FROM_REFERENCE));
        assert!(is_motion_uid(SEND_GRIPPER_COMMAND));
        assert!(!is_motion_uid(STOP));
        assert!(!is_motion_uid(KEEP_ALIVE));
        assert!(!is_motion_uid(GET_MEASURED_CARTESIAN_POSE));
        assert!(!is_motion_uid(READ_ALL_ACTIONS));
    }
}
