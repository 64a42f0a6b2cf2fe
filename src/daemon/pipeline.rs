//! One grasp command, stage by stage: latest frame → VCoT query → pixel → pose
//! → safety-checked grasp sequence. Every stage's result and timing lands in a
//! [`GraspRecord`]; the first stage that fails ends the command with its
//! reason, and nothing after it runs (so a bad model output never moves the arm).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use image::RgbImage;
use serde::Serialize;

use crate::arm::motion::{self, GraspReport, GraspTarget};
use crate::arm::{Arm, ArmError, ArmPose, ArmSettings, ArmState, CartesianSpeed, DryRunArm, KortexClient, PlannedMotion};
use crate::camera::{monotonic_now, Frame, FrameSource, PixelFormat};
use crate::geometry::{Base, Geometry, GraspPx, KortexPose, Pose, Tool};
use crate::model::{preprocess, CropRegion, GraspModel, PixelBox, PixelGrasp, QueryTimings};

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

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// The grasp sequence ran to the end (or, in dry-run, was planned and checked).
    Succeeded,
    /// Refused before any motion: bad model output, unreachable pose, outside the envelope.
    Refused,
    /// A stage failed at run time (camera, arm); the arm was sent Stop if it had moved.
    Failed,
    /// The operator stopped it.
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

#[derive(Debug, Clone, Serialize)]
pub struct PoseInfo {
    pub position_base_m: [f64; 3],
    pub yaw_deg: f64,
    pub width_m: f64,
    pub kortex_pose: KortexPose,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct StageTimings {
    pub frame_ms: f64,
    /// The model's own stages, in milliseconds.
    pub model: Option<QueryTimings>,
    pub model_ms: f64,
    pub geometry_ms: f64,
    pub arm_ms: f64,
    pub total_ms: f64,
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
    pub grasp_working: Option<PixelGrasp>,
    /// The same grasp in camera pixels.
    pub grasp_camera: Option<GraspPx>,
    pub pose: Option<PoseInfo>,
    /// Motion commands: sent (live) or recorded (dry-run).
    pub motions: Vec<PlannedMotion>,
    pub steps_done: usize,
    /// Measured opening after closing (live arm), metres.
    pub gripper_opening_m: Option<f64>,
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
            outcome: Outcome::Refused,
            stage: None,
            reason: None,
            timings: StageTimings::default(),
        }
    }

    fn end(&mut self, outcome: Outcome, stage: Stage, reason: impl ToString) {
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

/// The arm pose at capture time, which an eye-in-hand camera needs.
pub enum CapturePose {
    /// Eye-to-hand: the camera does not move with the arm.
    NotNeeded,
    /// Recorded frames: the pose they were taken at.
    Fixed(Pose<Base, Tool>),
    /// Live: read from the arm right after the frame.
    Measured(Arc<KortexClient>),
}

/// ArmPose (radians) → the geometry stage's typed pose, through the one Kortex-units conversion.
pub fn arm_pose_to_geometry(p: &ArmPose) -> Result<Pose<Base, Tool>, crate::geometry::GeometryError> {
    KortexPose {
        x: p.x,
        y: p.y,
        z: p.z,
        theta_x: p.theta_x.to_degrees(),
        theta_y: p.theta_y.to_degrees(),
        theta_z: p.theta_z.to_degrees(),
    }
    .to_pose()
}

/// The perception half of the pipeline (camera, model, geometry): runs on the
/// inference thread, which owns the model.
pub struct Perception {
    pub camera: Box<dyn FrameSource>,
    pub model: Box<dyn GraspModel>,
    pub geometry: Geometry,
    pub capture: CapturePose,
    pub frame_timeout: Duration,
}

/// What perception hands to the arm, plus the working image for annotation.
pub struct Perceived {
    pub target: GraspTarget,
    pub working: RgbImage,
}

impl Perception {
    /// Frame → model → pose. Fills `rec`; returns the grasp target, or `None`
    /// with `rec` ended at the failing stage. The working image is returned in
    /// both cases when a frame was taken, for the annotated image.
    pub fn perceive(&mut self, rec: &mut GraspRecord) -> (Option<GraspTarget>, Option<RgbImage>) {
        let t = Instant::now();
        let frame: Frame = match self.camera.latest(self.frame_timeout) {
            Ok(f) => f.clone(),
            Err(e) => {
                rec.end(Outcome::Failed, Stage::Camera, e);
                return (None, None);
            }
        };
        let capture = match &self.capture {
            CapturePose::NotNeeded => None,
            CapturePose::Fixed(p) => Some(*p),
            CapturePose::Measured(client) => {
                match client.get_measured_cartesian_pose().map_err(|e| e.to_string()).and_then(|p| {
                    arm_pose_to_geometry(&ArmPose::from_kortex(&p)).map_err(|e| e.to_string())
                }) {
                    Ok(p) => Some(p),
                    Err(e) => {
                        rec.end(Outcome::Failed, Stage::Arm, format!("reading the arm pose at capture time: {e}"));
                        return (None, None);
                    }
                }
            }
        };
        let now = monotonic_now();
        // Recorded frames carry their original timestamps: an age only means something
        // on this machine's clock, within the last minute.
        let age = now.checked_sub(frame.timestamp).filter(|a| *a < Duration::from_secs(60));
        rec.frame = Some(FrameInfo {
            index: frame.index,
            sequence: frame.sequence,
            width: frame.width,
            height: frame.height,
            pixel_format: frame.pixel_format,
            age_ms: age.map(|a| a.as_secs_f64() * 1e3),
        });
        let map = self.geometry.working;
        if (frame.width, frame.height) != (self.geometry.intrinsics.width, self.geometry.intrinsics.height) {
            rec.end(
                Outcome::Failed,
                Stage::Camera,
                format!(
                    "frame is {}x{} but the calibration is for {}x{}",
                    frame.width, frame.height, self.geometry.intrinsics.width, self.geometry.intrinsics.height
                ),
            );
            return (None, None);
        }
        let working = preprocess::working_image_from(&frame.rgb, map.x0, map.y0, map.side, self.model.working_size());
        rec.timings.frame_ms = t.elapsed().as_secs_f64() * 1e3;

        let t = Instant::now();
        let out = self.model.query(&working, &rec.object);
        rec.timings.model_ms = t.elapsed().as_secs_f64() * 1e3;
        let out = match out {
            Ok(o) => o,
            Err(e) => {
                rec.end(Outcome::Refused, Stage::Model, e);
                return (None, Some(working));
            }
        };
        rec.bbox = Some(out.bbox);
        rec.crop = Some(out.crop);
        rec.grasp_working = Some(out.grasp);
        rec.timings.model = Some(out.timings.clone());

        let t = Instant::now();
        let g = out.grasp;
        let gw = GraspPx { x: g.x, y: g.y, w: g.w, h: g.h, theta_deg: g.theta_deg };
        rec.grasp_camera = Some(map.grasp_to_camera(&gw));
        let pose = self.geometry.grasp_from_working(&gw, capture.as_ref(), capture.as_ref());
        rec.timings.geometry_ms = t.elapsed().as_secs_f64() * 1e3;
        let pose = match pose {
            Ok(p) => p,
            Err(e) => {
                rec.end(Outcome::Refused, Stage::Geometry, e);
                return (None, Some(working));
            }
        };
        let tool = pose.tool_pose.translation();
        rec.pose = Some(PoseInfo {
            position_base_m: [tool.x, tool.y, tool.z],
            yaw_deg: pose.opening_yaw_rad.to_degrees(),
            width_m: pose.width_m,
            kortex_pose: pose.kortex(),
        });
        // The arm adds its configured finger-axis offset to the opening direction.
        let target = GraspTarget { position: [tool.x, tool.y, tool.z], yaw: pose.opening_yaw_rad, opening: pose.width_m };
        (Some(target), Some(working))
    }
}

/// The arm half: a live Kortex link or a dry run that records the motions.
pub enum ArmLink {
    Live(KortexClient),
    DryRun(DryRunArm<KortexClient>),
}

impl ArmLink {
    pub fn is_dry_run(&self) -> bool {
        matches!(self, ArmLink::DryRun(_))
    }

    fn arm(&mut self) -> &mut dyn Arm {
        match self {
            ArmLink::Live(c) => c,
            ArmLink::DryRun(d) => d,
        }
    }
}

/// Refuses every motion command once the operator has said stop, so a grasp
/// sequence cannot carry on to its next step after a Stop raced it.
pub struct Interlock<'a> {
    pub arm: &'a mut dyn Arm,
    pub stopped: &'a AtomicBool,
    /// Motion commands that went through, in order (the record of a live grasp).
    pub sent: Vec<PlannedMotion>,
}

impl Interlock<'_> {
    fn check(&self) -> Result<(), ArmError> {
        if self.stopped.load(Ordering::SeqCst) {
            Err(ArmError::InvalidInput("stopped by the operator".into()))
        } else {
            Ok(())
        }
    }
}

impl Arm for Interlock<'_> {
    fn move_to_pose(&mut self, target: &ArmPose, speed: &CartesianSpeed, timeout: Duration) -> Result<(), ArmError> {
        self.check()?;
        self.sent.push(PlannedMotion::MoveTo { target: *target, speed: *speed });
        self.arm.move_to_pose(target, speed, timeout)
    }
    fn home(&mut self, action_name: &str, timeout: Duration) -> Result<(), ArmError> {
        self.check()?;
        self.sent.push(PlannedMotion::Home { action_name: action_name.to_string() });
        self.arm.home(action_name, timeout)
    }
    fn set_gripper(&mut self, position: f64, timeout: Duration) -> Result<f64, ArmError> {
        self.check()?;
        self.sent.push(PlannedMotion::Gripper { position });
        self.arm.set_gripper(position, timeout)
    }
    fn stop(&mut self) -> Result<(), ArmError> {
        self.arm.stop()
    }
    fn emergency_stop(&mut self) -> Result<(), ArmError> {
        self.arm.emergency_stop()
    }
    fn clear_faults(&mut self) -> Result<(), ArmError> {
        self.arm.clear_faults()
    }
    fn measured_pose(&mut self) -> Result<ArmPose, ArmError> {
        self.arm.measured_pose()
    }
    fn measured_gripper(&mut self) -> Result<Option<f64>, ArmError> {
        self.arm.measured_gripper()
    }
    fn arm_state(&mut self) -> Result<ArmState, ArmError> {
        self.arm.arm_state()
    }
}

/// Runs the checked grasp sequence for a perceived target and completes `rec`.
pub fn execute(link: &mut ArmLink, target: &GraspTarget, settings: &ArmSettings, stopped: &AtomicBool, rec: &mut GraspRecord) {
    let t = Instant::now();
    let dry = link.is_dry_run();
    let mut lock = Interlock { arm: link.arm(), stopped, sent: Vec::new() };
    let result: Result<GraspReport, ArmError> = motion::run_grasp(&mut lock, target, settings);
    let sent = std::mem::take(&mut lock.sent);
    rec.timings.arm_ms = t.elapsed().as_secs_f64() * 1e3;
    rec.motions = match link {
        ArmLink::DryRun(d) => d.take_plan(),
        ArmLink::Live(_) => sent,
    };
    match result {
        Ok(report) => {
            rec.steps_done = report.steps_done;
            rec.outcome = Outcome::Succeeded;
            // A dry run measures nothing; a live one checks what the fingers closed on.
            if let (false, Some(p)) = (dry, report.closed_position) {
                rec.gripper_opening_m = Some(motion::opening_of(p, settings));
                if let Some(why) = motion::grasp_missed(p, target.opening, settings) {
                    rec.end(Outcome::Missed, Stage::Arm, why);
                }
            }
        }
        Err(e) if stopped.load(Ordering::SeqCst) => rec.end(Outcome::Stopped, Stage::Arm, e),
        // Refusals before anything moved: the plan failed the envelope.
        Err(e @ (ArmError::Safety(_) | ArmError::InvalidInput(_))) => rec.end(Outcome::Refused, Stage::Safety, e),
        Err(e) => rec.end(Outcome::Failed, Stage::Arm, e),
    }
    if dry && rec.outcome == Outcome::Succeeded {
        log::info!("dry-run: {} motion commands planned, none sent", rec.motions.len());
    }
}
