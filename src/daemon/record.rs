//! What one command did: the [`GraspRecord`] behind `last`, `--wait`, the log line
//! and `out_dir/grasp-N.json`.
//!
//! One unit convention in every record: metres, degrees, milliseconds, with the
//! unit in the field name (`x_m`, `theta_x_deg`, `linear_speed_mps`, `total_ms`);
//! no radians. Boxes and pixel grasps are the model's types, in pixels. A motion
//! is `sent` only when its frame was written to the arm link.

use serde::Serialize;

use crate::arm::{CartesianSpeed, PlannedMotion};
use crate::camera::PixelFormat;
use crate::geometry::{Base, KortexPose, Pose, Tool};
use crate::grasp::GraspRect;
use crate::model::kind_check::KindLook;
use crate::model::{CropRegion, PixelBox, QueryTimings};

/// Where a command ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    Camera,
    Model,
    Geometry,
    Safety,
    Arm,
}

/// How a command ended. New outcomes go here; [`GraspRecord::summary`] and the
/// JSON (snake_case) pick them up without further changes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// The grasp sequence ran to the end (or, in dry-run, was planned and checked).
    Succeeded,
    /// Refused before any motion: bad model output, unreachable pose, outside the envelope.
    Refused,
    /// A stage failed at run time (camera, arm); the arm was sent Stop if it had moved.
    Failed,
    /// The operator stopped it (or the daemon shut down).
    Stopped,
    /// The sequence ran, but the gripper closed on nothing (or stopped at another width
    /// than the predicted one): `gripper_opening_m` says where.
    Missed,
}

#[derive(Debug, Clone, Serialize)]
pub struct FrameInfo {
    pub index: u64,
    pub sequence: u32,
    pub width: u32,
    pub height: u32,
    pub pixel_format: PixelFormat,
    /// Capture-to-use delay, when the frame's clock is this machine's monotonic clock.
    pub age_ms: Option<f64>,
}

/// A tool pose in the base frame: metres and degrees (the Kortex convention,
/// extrinsic X-Y-Z), named with their units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ToolPose {
    pub x_m: f64,
    pub y_m: f64,
    pub z_m: f64,
    pub theta_x_deg: f64,
    pub theta_y_deg: f64,
    pub theta_z_deg: f64,
}

impl From<&Pose<Base, Tool>> for ToolPose {
    fn from(p: &Pose<Base, Tool>) -> Self {
        (&KortexPose::from_pose(p)).into()
    }
}

impl From<&KortexPose> for ToolPose {
    fn from(p: &KortexPose) -> Self {
        ToolPose {
            x_m: p.x,
            y_m: p.y,
            z_m: p.z,
            theta_x_deg: p.theta_x,
            theta_y_deg: p.theta_y,
            theta_z_deg: p.theta_z,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct PoseInfo {
    pub position_base_m: [f64; 3],
    /// Opening direction about base z.
    pub yaw_deg: f64,
    pub width_m: f64,
    /// The grasp's tool pose, as the arm is asked to reach it.
    pub tool_pose: ToolPose,
}

/// One motion command of a grasp.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum MotionKind {
    MoveTo {
        target: ToolPose,
        linear_speed_mps: f64,
        angular_speed_dps: f64,
    },
    Home {
        action_name: String,
    },
    /// Gripper position: 0 = fully open, 1 = fully closed.
    Gripper {
        closed_fraction: f64,
    },
    Stop,
}

impl From<&PlannedMotion> for MotionKind {
    fn from(m: &PlannedMotion) -> Self {
        match m {
            PlannedMotion::MoveTo { target, speed } => MotionKind::MoveTo {
                target: target.into(),
                linear_speed_mps: speed.linear_mps,
                angular_speed_dps: speed.angular_radps.to_degrees(),
            },
            PlannedMotion::Home { action_name } => MotionKind::Home { action_name: action_name.clone() },
            PlannedMotion::Gripper { position } => MotionKind::Gripper { closed_fraction: *position },
            PlannedMotion::Stop => MotionKind::Stop,
        }
    }
}

impl MotionKind {
    pub fn move_to(target: &Pose<Base, Tool>, speed: &CartesianSpeed) -> Self {
        (&PlannedMotion::MoveTo { target: *target, speed: *speed }).into()
    }
}

/// A motion command and whether its frame reached the arm link.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MotionRecord {
    #[serde(flatten)]
    pub motion: MotionKind,
    /// Written to the arm. False in dry-run (planned only) and for a command that
    /// was refused or failed before its frame went out.
    pub sent: bool,
}

impl std::fmt::Display for MotionKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            MotionKind::MoveTo { target: t, linear_speed_mps, .. } => write!(
                f,
                "move to ({:.4}, {:.4}, {:.4}) m, ({:.2}, {:.2}, {:.2})° at {linear_speed_mps:.2} m/s",
                t.x_m, t.y_m, t.z_m, t.theta_x_deg, t.theta_y_deg, t.theta_z_deg
            ),
            MotionKind::Home { action_name } => write!(f, "run action \"{action_name}\""),
            MotionKind::Gripper { closed_fraction } => {
                write!(f, "gripper to {closed_fraction:.3} (0 open, 1 closed)")
            }
            MotionKind::Stop => write!(f, "stop"),
        }
    }
}

/// The model's own stages, milliseconds.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ModelTimings {
    pub preprocess_ms: f64,
    pub encode_image_ms: f64,
    pub detect_ms: f64,
    pub encode_crop_ms: f64,
    pub grasp_ms: f64,
    pub total_ms: f64,
}

impl From<&QueryTimings> for ModelTimings {
    fn from(t: &QueryTimings) -> Self {
        let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
        ModelTimings {
            preprocess_ms: ms(t.preprocess),
            encode_image_ms: ms(t.encode_image),
            detect_ms: ms(t.detect),
            encode_crop_ms: ms(t.encode_crop),
            grasp_ms: ms(t.grasp),
            total_ms: ms(t.total),
        }
    }
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct StageTimings {
    pub frame_ms: f64,
    /// The model's own stages.
    pub model: Option<ModelTimings>,
    pub model_ms: f64,
    pub geometry_ms: f64,
    pub arm_ms: f64,
    /// From the command leaving the queue to its end: frame, model, geometry and arm.
    pub total_ms: f64,
}

/// The lift check's second look, in working-image pixels: where the held object should
/// appear (the first box moved by the lift) and where the model now sees the named object.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LiftLook {
    pub expected: PixelBox,
    pub seen: Option<PixelBox>,
    /// Why the model gave no box, when it gave none.
    pub refused: Option<String>,
    pub iou: f64,
    pub held: bool,
}

/// Everything one command did, for the operator, the logs and `last`.
#[derive(Debug, Clone, Serialize)]
pub struct GraspRecord {
    pub id: u64,
    pub object: String,
    pub dry_run: bool,
    pub frame: Option<FrameInfo>,
    pub bbox: Option<PixelBox>,
    pub crop: Option<CropRegion>,
    /// In working-image pixels.
    pub grasp_working: Option<GraspRect>,
    /// The same grasp in camera pixels.
    pub grasp_camera: Option<GraspRect>,
    pub pose: Option<PoseInfo>,
    /// Motion commands in order: sent (live) or planned (dry-run, `sent: false`).
    pub motions: Vec<MotionRecord>,
    /// Grasp steps that completed, on failure too.
    pub steps_done: usize,
    /// Measured opening after closing (live arm), metres.
    pub gripper_opening_m: Option<f64>,
    /// The kind check's reading of the model's box (`[model] kind_check`), when it ran.
    pub kind_check: Option<KindLook>,
    /// The lift check's second look (`[arm] lift_check_m`), when it ran.
    pub lift_check: Option<LiftLook>,
    pub outcome: Outcome,
    pub stage: Option<Stage>,
    pub reason: Option<String>,
    pub timings: StageTimings,
}

impl GraspRecord {
    pub fn new(id: u64, object: &str, dry_run: bool) -> GraspRecord {
        GraspRecord {
            id,
            object: object.to_string(),
            dry_run,
            frame: None,
            bbox: None,
            crop: None,
            grasp_working: None,
            grasp_camera: None,
            pose: None,
            motions: Vec::new(),
            steps_done: 0,
            gripper_opening_m: None,
            kind_check: None,
            lift_check: None,
            outcome: Outcome::Refused,
            stage: None,
            reason: None,
            timings: StageTimings::default(),
        }
    }

    pub fn end(&mut self, outcome: Outcome, stage: Stage, reason: impl ToString) {
        self.outcome = outcome;
        self.stage = Some(stage);
        self.reason = Some(reason.to_string());
    }

    /// One line for logs and the CLI.
    pub fn summary(&self) -> String {
        let mut s = format!("#{} {:?} \"{}\"", self.id, self.outcome, self.object);
        if let Some(p) = &self.pose {
            let [x, y, z] = p.position_base_m;
            s += &format!(" at ({x:.3}, {y:.3}, {z:.3}) m yaw {:.1}° width {:.1} mm", p.yaw_deg, p.width_m * 1e3);
        }
        if let (Some(stage), Some(r)) = (self.stage, &self.reason) {
            s += &format!(" [{stage:?}: {r}]");
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Regression: `motions[].target` was radians beside `pose.kortex_pose` in degrees.
    #[test]
    fn record_angles_are_degrees_with_units_in_the_names() {
        let pose = Pose::<Base, Tool>::top_down(0.5, 0.1, 0.2, std::f64::consts::FRAC_PI_2);
        let speed = CartesianSpeed { linear_mps: 0.1, angular_radps: std::f64::consts::FRAC_PI_6 };
        let m = MotionRecord { motion: MotionKind::move_to(&pose, &speed), sent: true };
        let v = serde_json::to_value(&m).unwrap();
        assert_eq!(v["kind"], "move_to");
        assert_eq!(v["sent"], true);
        assert!((v["target"]["theta_x_deg"].as_f64().unwrap() - 180.0).abs() < 1e-9);
        assert!((v["target"]["theta_z_deg"].as_f64().unwrap() - 90.0).abs() < 1e-9);
        assert_eq!(v["target"]["x_m"], 0.5);
        assert!((v["angular_speed_dps"].as_f64().unwrap() - 30.0).abs() < 1e-9);
        let g = serde_json::to_value(MotionRecord {
            motion: (&PlannedMotion::Gripper { position: 0.4 }).into(),
            sent: false,
        })
        .unwrap();
        assert_eq!((g["kind"].as_str(), g["closed_fraction"].as_f64()), (Some("gripper"), Some(0.4)));
        // The model's stage times carry their unit too (they were bare "detect", "total").
        let t = QueryTimings { detect: std::time::Duration::from_millis(12), ..QueryTimings::default() };
        let t = serde_json::to_value(ModelTimings::from(&t)).unwrap();
        assert_eq!(t["detect_ms"], 12.0);
        assert!(t.as_object().unwrap().keys().all(|k| k.ends_with("_ms")), "{t}");
        // No bare angle field anywhere in a record's motion or pose.
        let text = v.to_string();
        for bare in ["\"theta_x\"", "\"x\"", "\"angular_radps\""] {
            assert!(!text.contains(bare), "{bare} in {text}");
        }
    }
}
