//! One grasp command, stage by stage: latest frame → VCoT query → pixel → pose
//! → safety-checked grasp sequence. Every stage's result and timing lands in a
//! [`GraspRecord`]; the first stage that fails ends the command with its
//! reason, and nothing after it runs (so a bad model output never moves the arm).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use image::RgbImage;

use crate::arm::motion::{self, GraspReport, GraspTarget, HeldCheck};
use crate::arm::{ArmControl, ArmError, ArmMotion, ArmSettings, CartesianSpeed, Interrupt, PlannedMotion};
use crate::camera::{Frame, FrameSource};
use crate::clock::monotonic_now;
use crate::geometry::{Base, Geometry, Point, Pose, Tool};
use crate::model::check;
use crate::model::decode::PixelBox;
use crate::model::kind_check::KindCheck;
use crate::model::{preprocess, GraspModel};

pub use super::record::{
    FrameInfo, GraspRecord, LiftLook, ModelTimings, MotionKind, MotionRecord, Outcome, PoseInfo, Stage, StageTimings,
    ToolPose,
};

/// The arm pose at capture time, which an eye-in-hand camera needs.
pub enum CapturePose {
    /// Eye-to-hand: the camera does not move with the arm.
    NotNeeded,
    /// Recorded frames: the pose they were taken at.
    Fixed(Pose<Base, Tool>),
    /// Live: read from the arm right after the frame, on the control link.
    Measured(Arc<dyn ArmControl>),
    /// Eye-to-hand, live: the arm's pose is read right after the frame, and a frame that shows
    /// the gripper over the working image is refused (the arm hides the table it would grasp
    /// from; its Home must leave the view clear). Geometry does not use the pose.
    Watched(Arc<dyn ArmControl>),
}

/// The perception half of the pipeline (camera, model, geometry): runs on the
/// inference thread, which owns the model.
pub struct Perception {
    pub camera: Box<dyn FrameSource>,
    pub model: Box<dyn GraspModel>,
    pub geometry: Geometry,
    pub capture: CapturePose,
    pub frame_timeout: Duration,
    /// `[model] grasp_box_margin`: the check of the model's answer before any pose is planned.
    pub grasp_box_margin: f64,
    /// `[model] kind_check`: the second opinion on the model's box, when configured.
    pub kind_check: Option<KindCheck>,
}

/// What the lift check compares: the first look's box of the named object and the grasp
/// it became (the arm's record of the command carries both).
#[derive(Debug, Clone, Copy)]
pub struct FirstLook {
    pub bbox: PixelBox,
    pub target: GraspTarget,
}

/// How many frames the lift check waits through for one exposed after the lift stopped.
const LIFT_CHECK_FRAMES: usize = 5;

/// What perception hands to the arm, plus the working image for annotation.
pub struct Perceived {
    pub target: GraspTarget,
    pub working: RgbImage,
}

impl Perception {
    /// The tool pose geometry needs for the frame just taken (`None` where it needs none), or
    /// why the command ends: the arm's pose could not be read, or (eye-to-hand, watched) the
    /// gripper shows over the working image.
    fn capture_pose(&self) -> Result<Option<Pose<Base, Tool>>, (Outcome, Stage, String)> {
        let read = |control: &Arc<dyn ArmControl>| {
            control
                .measured_pose()
                .map_err(|e| (Outcome::Failed, Stage::Arm, format!("reading the arm pose at capture time: {e}")))
        };
        match &self.capture {
            CapturePose::NotNeeded => Ok(None),
            CapturePose::Fixed(p) => Ok(Some(*p)),
            CapturePose::Measured(control) => read(control).map(Some),
            CapturePose::Watched(control) => {
                let tool = read(control)?;
                match self.geometry.gripper_in_view(&tool) {
                    // Geometry does not use the pose eye-to-hand.
                    None => Ok(None),
                    Some(px) => {
                        let t = tool.translation();
                        Err((
                            Outcome::Refused,
                            Stage::Camera,
                            format!(
                                "the arm is in the camera's view: the gripper at ({:.3}, {:.3}, {:.3}) m shows at \
                                 ({:.0}, {:.0}) px, over the working image; send it Home, out of the view, and ask again",
                                t.x, t.y, t.z, px.x, px.y
                            ),
                        ))
                    }
                }
            }
        }
    }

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
        let capture = match self.capture_pose() {
            Ok(p) => p,
            Err((outcome, stage, why)) => {
                rec.end(outcome, stage, why);
                return (None, None);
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
        rec.timings.model = Some((&out.timings).into());
        if let Err(reason) = check::grasp_in_box(&out, self.grasp_box_margin) {
            rec.end(Outcome::Refused, Stage::Model, reason);
            return (None, Some(working));
        }
        if let Some(kind) = self.kind_check.as_mut() {
            match kind.look(&working, &out.bbox, (out.grasp.x, out.grasp.y), &rec.object) {
                Ok(Some(look)) if !look.passed => {
                    rec.end(Outcome::Refused, Stage::Model, look.reason(&rec.object));
                    rec.kind_check = Some(look);
                    return (None, Some(working));
                }
                Ok(look) => rec.kind_check = look,
                // A check that cannot run does not pass: the arm stays still.
                Err(e) => {
                    rec.end(Outcome::Failed, Stage::Model, format!("the kind check failed: {e}"));
                    return (None, Some(working));
                }
            }
        }
        let t = Instant::now();
        let gw = out.grasp;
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
            tool_pose: (&pose.tool_pose).into(),
        });
        // Geometry chose the wrist yaw (finger axis, nearer half-turn); the arm moves to
        // exactly this pose after its envelope checks.
        let target = GraspTarget { tool_pose: pose.tool_pose, opening_m: pose.width_m };
        (Some(target), Some(working))
    }

    /// The lift check's second look, the fingers closed and the arm `lift_m` above the grasp:
    /// a fresh frame, the model asked for the same object, and the box it finds compared
    /// with where the held object must now appear (the first box moved by the lift's image
    /// shift). A wrong-object grasp shows as the named object seen elsewhere, since the
    /// neighbour it was taken for has left its place. Seen nowhere counts against: what
    /// cannot be confirmed is not carried.
    pub fn look_again(
        &mut self,
        object: &str,
        first: &FirstLook,
        lift_m: f64,
        min_iou: f64,
    ) -> Result<LiftLook, String> {
        // The fixed camera's view of the grasp point, before and after the lift.
        let base_t_cam = crate::geometry::grasp::camera_pose(&self.geometry.extrinsics, None)
            .map_err(|_| "the lift check needs a fixed (eye-to-hand) camera".to_string())?;
        let cam_t_base = base_t_cam.inverse();
        let project = |dz: f64| {
            let p = first.target.tool_pose.translation();
            let c = cam_t_base * Point::<Base>::xyz(p.x, p.y, p.z + dz);
            let px = self.geometry.intrinsics.project(&c.p.coords)?;
            Some(self.geometry.working.camera_to_working(px.x, px.y))
        };
        let (Some(a), Some(b)) = (project(0.0), project(lift_m)) else {
            return Err("the grasp point does not project into the camera".into());
        };
        let expected = first.bbox.shifted(b.0 - a.0, b.1 - a.1);
        let since = monotonic_now();
        let mut frame = None;
        for _ in 0..LIFT_CHECK_FRAMES {
            match self.camera.latest(self.frame_timeout) {
                Ok(f) if f.timestamp >= since => {
                    frame = Some(f.clone());
                    break;
                }
                Ok(_) => continue,
                Err(e) => return Err(format!("no frame to look again with: {e}")),
            }
        }
        let Some(frame) = frame else {
            return Err(format!("no frame exposed after the lift within {LIFT_CHECK_FRAMES} frames"));
        };
        let map = self.geometry.working;
        let working = preprocess::working_image_from(&frame.rgb, map.x0, map.y0, map.side, self.model.working_size());
        let (seen, refused) = match self.model.query(&working, object) {
            Ok(o) => (Some(o.bbox), None),
            Err(e) => (None, Some(e.to_string())),
        };
        let iou = seen.map_or(0.0, |s| s.iou(&expected));
        Ok(LiftLook { expected, seen, refused, iou, held: iou >= min_iou })
    }
}

/// The lift check of one command. `look_with` takes the second look ([`Perception::look_again`]
/// on this thread in the simulated cell's trials; the daemon's arm thread asks the inference
/// thread, which owns the camera and the model); the verdict and the record are the same.
pub struct LiftCheck<F> {
    object: String,
    first: FirstLook,
    look_with: F,
    /// The look taken, for the command's record.
    pub look: Option<LiftLook>,
}

impl<F: FnMut(&str, &FirstLook) -> Result<LiftLook, String>> LiftCheck<F> {
    /// The check for a perceived command (its first box is in `rec`), when `[arm]
    /// lift_check_m` asks for one.
    pub fn for_command(rec: &GraspRecord, target: GraspTarget, settings: &ArmSettings, look_with: F) -> Option<Self> {
        let bbox = rec.bbox.filter(|_| settings.lift_check_m > 0.0)?;
        Some(LiftCheck { object: rec.object.clone(), first: FirstLook { bbox, target }, look_with, look: None })
    }
}

impl<F: FnMut(&str, &FirstLook) -> Result<LiftLook, String>> HeldCheck for LiftCheck<F> {
    fn check_held(&mut self) -> Result<(), String> {
        let look = (self.look_with)(&self.object, &self.first)?;
        let verdict = lift_verdict(&look, &self.object);
        self.look = Some(look);
        verdict
    }
}

/// A second look's verdict, worded for the record.
fn lift_verdict(look: &LiftLook, object: &str) -> Result<(), String> {
    let b = |b: &PixelBox| format!("({}, {}, {}, {})", b.x1, b.y1, b.x2, b.y2);
    match (&look.seen, look.held) {
        (_, true) => Ok(()),
        (None, false) => Err(format!(
            "after the lift the model finds no \"{object}\" ({}; the held object should be at {}): not confirmed",
            look.refused.as_deref().unwrap_or("no box"),
            b(&look.expected)
        )),
        (Some(s), false) => Err(format!(
            "after the lift the model sees \"{object}\" at {}, not where the held object is ({}, IoU {:.2}): another object was taken",
            b(s),
            b(&look.expected),
            look.iou
        )),
    }
}

/// Refuses every motion command once the operator has said stop, so a grasp
/// sequence cannot carry on to its next step after a Stop raced it; and records
/// each motion command with whether its frame reached the arm.
pub struct Interlock<'a> {
    pub arm: &'a mut dyn ArmMotion,
    pub stopped: &'a AtomicBool,
    /// Motion commands in order, `sent` when the link wrote a motion frame for it.
    pub sent: Vec<MotionRecord>,
}

impl Interlock<'_> {
    fn check(&self) -> Result<(), ArmError> {
        if self.stopped.load(Ordering::SeqCst) {
            Err(ArmError::StoppedByOperator)
        } else {
            Ok(())
        }
    }

    /// Runs one motion command and records it; `sent` from the link's frame count.
    fn record<T>(
        &mut self,
        motion: PlannedMotion,
        f: impl FnOnce(&mut dyn ArmMotion) -> Result<T, ArmError>,
    ) -> Result<T, ArmError> {
        self.check()?;
        let before = self.arm.motion_frames_sent();
        let result = f(&mut *self.arm);
        let after = self.arm.motion_frames_sent();
        let sent = matches!((before, after), (Some(b), Some(a)) if a > b);
        self.sent.push(MotionRecord { motion: (&motion).into(), sent });
        result
    }
}

impl ArmMotion for Interlock<'_> {
    fn move_to_pose(
        &mut self,
        target: &Pose<Base, Tool>,
        speed: &CartesianSpeed,
        timeout: Duration,
    ) -> Result<(), ArmError> {
        self.record(PlannedMotion::MoveTo { target: *target, speed: *speed }, |a| {
            a.move_to_pose(target, speed, timeout)
        })
    }
    fn home(&mut self, action_name: &str, timeout: Duration) -> Result<(), ArmError> {
        self.record(PlannedMotion::Home { action_name: action_name.to_string() }, |a| a.home(action_name, timeout))
    }
    fn set_gripper(&mut self, position: f64, timeout: Duration) -> Result<f64, ArmError> {
        self.record(PlannedMotion::Gripper { position }, |a| a.set_gripper(position, timeout))
    }
    fn stop(&mut self) -> Result<(), ArmError> {
        self.arm.stop()
    }
    fn begin_sequence(&mut self) {
        self.arm.begin_sequence()
    }
    fn end_sequence(&mut self) {
        self.arm.end_sequence()
    }
    fn motion_frames_sent(&self) -> Option<u64> {
        self.arm.motion_frames_sent()
    }
    fn interrupt(&self) -> Option<Interrupt> {
        self.arm.interrupt()
    }
    fn is_dry_run(&self) -> bool {
        self.arm.is_dry_run()
    }
    fn take_plan(&mut self) -> Option<Vec<PlannedMotion>> {
        self.arm.take_plan()
    }
}

/// Runs the checked grasp sequence for a perceived target on the motion link (a live one
/// or a dry run that records the motions) and completes `rec`.
/// `check` answers the lift check (`[arm] lift_check_m`); without one a plan that has the
/// check puts the object back.
pub fn execute(
    link: &mut dyn ArmMotion,
    target: &GraspTarget,
    settings: &ArmSettings,
    stopped: &AtomicBool,
    rec: &mut GraspRecord,
    check: Option<&mut dyn HeldCheck>,
) {
    let t = Instant::now();
    let dry = link.is_dry_run();
    let mut lock = Interlock { arm: &mut *link, stopped, sent: Vec::new() };
    let mut report = GraspReport::default();
    let result = motion::plan_grasp(target, settings)
        .and_then(|plan| motion::execute_plan_checked(&mut lock, &plan, settings, &mut report, check));
    let sent = std::mem::take(&mut lock.sent);
    rec.timings.arm_ms = t.elapsed().as_secs_f64() * 1e3;
    rec.steps_done = report.steps_done;
    rec.motions = match link.take_plan() {
        // Planned, never sent.
        Some(plan) => plan.iter().map(|m| MotionRecord { motion: m.into(), sent: false }).collect(),
        None => sent,
    };
    match result {
        Ok(()) => {
            rec.outcome = Outcome::Succeeded;
            // A dry run measures nothing; a live one checked what the fingers closed on (and
            // on a miss let go in place, before the lift).
            if let (false, Some(p)) = (dry, report.closed_position) {
                rec.gripper_opening_m = Some(motion::opening_of(p, settings));
                if let Some(why) = report.missed.take() {
                    rec.end(Outcome::Missed, Stage::Arm, why);
                } else if let Some(why) = report.put_back.take() {
                    rec.end(Outcome::Missed, Stage::Model, format!("lift check: {why}; put back"));
                }
            }
        }
        Err(e) if stopped.load(Ordering::SeqCst) => rec.end(Outcome::Stopped, Stage::Arm, e),
        // Refusals before anything moved: the plan failed the envelope.
        Err(e @ (ArmError::Safety(_) | ArmError::InvalidInput(_) | ArmError::BadPose { .. })) => {
            rec.end(Outcome::Refused, Stage::Safety, e)
        }
        Err(e) => rec.end(Outcome::Failed, Stage::Arm, e),
    }
    if dry && rec.outcome == Outcome::Succeeded {
        log::info!("dry-run: {} motion commands planned, none sent", rec.motions.len());
    }
}
