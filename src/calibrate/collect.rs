//! The collection loop ([`collect`]): move, settle, capture, detect, solve, check and
//! record each pose; and `graspd calibrate collect` itself ([`run_collect`]), which
//! loads and opens everything the loop needs.

use std::path::Path;
use std::time::Duration;

use nalgebra::Vector2;

use super::output::write_samples;
use super::poses::{auto_poses, check_poses, load_poses};
use super::quality::{ambiguity, pose_change, select};
use super::{
    solve_planar_pnp, tag_corners, AprilTagDetector, CollectError, CollectOptions, CollectReport, CollectSettings,
    CollectedSample, PnpSolution, PoseSource, SkippedPose, TagDetection, TargetDetector,
};
use crate::arm::motion::move_checked;
use crate::arm::{Arm, ArmCredentials, ArmSettings};
use crate::camera::{CameraError, CameraSettings, FrameSource};
use crate::geometry::frames::{Base, KortexPose, Pose, Tool};
use crate::geometry::handeye::SampleRecord;
use crate::geometry::intrinsics::Intrinsics;
use crate::geometry::GeometryError;

/// Runs the collection. All poses are checked before the first move.
#[allow(clippy::too_many_arguments)]
pub fn collect(
    arm: &mut dyn Arm,
    camera: &mut dyn FrameSource,
    detector: &mut dyn TargetDetector,
    intrinsics: &Intrinsics,
    poses: &[Pose<Base, Tool>],
    settings: &ArmSettings,
    opts: &CollectOptions,
) -> Result<CollectReport, CollectError> {
    intrinsics.validate()?;
    check_poses(poses, settings)?;
    let mut report = CollectReport {
        poses: poses.len(),
        samples: Vec::new(),
        skipped: Vec::new(),
        out: opts.out.as_ref().map(|p| p.display().to_string()),
        enough_for_solve: false,
    };
    if let Some(out) = &opts.out {
        write_samples(out, &[])?; // fail on an unwritable path before moving
    }
    let object = tag_corners(opts.tag_size_m);
    for (index, target) in poses.iter().enumerate() {
        let collected = report.samples.len();
        let arm_err = |source| CollectError::Arm { index, collected, source };
        log::info!("calibration pose {}/{}: {target}", index + 1, poses.len());
        move_checked(arm, target, settings).map_err(arm_err)?;
        let arrival = crate::clock::monotonic_now();
        std::thread::sleep(opts.settle);
        let ready = arrival + opts.settle;
        let before = arm.measured_pose().map_err(arm_err)?;
        let outcome = capture(camera, detector, intrinsics, &object, ready, opts).map_err(|e| match e {
            CaptureError::Camera(source) => CollectError::Camera { index, collected, source },
            CaptureError::Other(e) => e,
        })?;
        let after = arm.measured_pose().map_err(arm_err)?;
        let commanded = KortexPose::from_pose(target);
        let skip = |report: &mut CollectReport, reason: String| {
            log::warn!("calibration pose {index} skipped: {reason}");
            report.skipped.push(SkippedPose { index, commanded, reason });
        };
        let (det, sol, seq) = match outcome {
            Ok(v) => v,
            Err(reason) => {
                skip(&mut report, reason);
                continue;
            }
        };
        let (mm, deg) = pose_change(&before, &after);
        if mm > opts.max_capture_motion_mm || deg > opts.max_capture_motion_deg {
            skip(&mut report, format!("the arm moved {mm:.2} mm / {deg:.3}° during the capture; increase settle_s"));
            continue;
        }
        let measured = KortexPose::from_pose(&before);
        let record = SampleRecord {
            base_t_gripper: None,
            robot_pose: Some(measured),
            cam_t_target: Some(sol.cam_t_target.to_rows()),
            target_rvec: None,
            target_tvec_m: None,
            note: Some(format!(
                "pose {index}: tag {} margin {:.1} reprojection {:.3} px frame {seq}",
                det.id, det.decision_margin, sol.rms_px
            )),
        };
        report.samples.push(CollectedSample {
            index,
            commanded,
            measured,
            tag_id: det.id,
            decision_margin: det.decision_margin,
            reprojection_rms_px: sol.rms_px,
            flip_rms_px: sol.alternative_rms_px,
            distance_m: sol.cam_t_target.translation().norm(),
            frame_sequence: seq,
            record,
        });
        if let Some(out) = &opts.out {
            write_samples(out, &report.records())?;
        }
    }
    report.enough_for_solve = report.samples.len() >= 3;
    Ok(report)
}

enum CaptureError {
    Camera(CameraError),
    Other(CollectError),
}

/// Frame → detection → pose; `Ok(Err(reason))` for a view to skip.
fn capture(
    camera: &mut dyn FrameSource,
    detector: &mut dyn TargetDetector,
    intr: &Intrinsics,
    object: &[Vector2<f64>; 4],
    ready: Duration,
    opts: &CollectOptions,
) -> Result<Result<(TagDetection, PnpSolution, u32), String>, CaptureError> {
    // A frame exposed before the arm settled would pair a stale image with the new pose.
    let mut stale = 0;
    let frame = loop {
        let f = camera.latest(opts.frame_timeout).map_err(CaptureError::Camera)?;
        if f.timestamp >= ready {
            break f;
        }
        stale += 1;
        if stale > opts.max_stale_frames {
            let age = ready.saturating_sub(f.timestamp);
            return Ok(Err(format!(
                "no frame exposed after the arm settled ({stale} frames, the last {:.3} s too early); does the camera stamp frames with CLOCK_MONOTONIC?",
                age.as_secs_f64()
            )));
        }
    };
    if (frame.width, frame.height) != (intr.width, intr.height) {
        return Err(CaptureError::Other(
            GeometryError::SizeMismatch {
                file_width: intr.width,
                file_height: intr.height,
                cam_width: frame.width,
                cam_height: frame.height,
            }
            .into(),
        ));
    }
    let seq = frame.sequence;
    let grey = image::imageops::grayscale(&frame.rgb);
    let dets = detector.detect(&grey).map_err(CaptureError::Other)?;
    let det = match select(&dets, opts) {
        Ok(d) => d,
        Err(reason) => return Ok(Err(reason)),
    };
    let px: Vec<Vector2<f64>> = det.corners_px.iter().map(|c| Vector2::new(c[0], c[1])).collect();
    let sol = match solve_planar_pnp(intr, object, &px, &opts.undistort) {
        Ok(s) => s,
        Err(e) => return Ok(Err(format!("tag {}: pose estimation failed: {e}", det.id))),
    };
    if sol.rms_px > opts.max_reprojection_px {
        return Ok(Err(format!(
            "tag {}: corners reproject with {:.3} px RMS (max {} px): blurred, occluded or wrong intrinsics",
            det.id, sol.rms_px, opts.max_reprojection_px
        )));
    }
    if let Some(reason) = ambiguity(&sol, opts) {
        return Ok(Err(format!("tag {}: {reason}", det.id)));
    }
    Ok(Ok((det, sol, seq)))
}

/// `graspd calibrate collect`: loads the intrinsics, opens the camera, checks every pose,
/// loads libapriltag, connects to the arm, collects and writes `out`.
#[allow(clippy::too_many_arguments)]
pub fn run_collect(
    arm: &ArmSettings,
    credentials: &ArmCredentials,
    camera: &CameraSettings,
    intrinsics_path: &Path,
    settings: &CollectSettings,
    poses: &PoseSource,
    out: &Path,
) -> Result<CollectReport, CollectError> {
    let problems = settings.validate();
    if !problems.is_empty() {
        return Err(CollectError::Settings(problems));
    }
    let arm_problems = arm.validate();
    if !arm_problems.is_empty() {
        return Err(CollectError::Settings(arm_problems.into_iter().map(|(k, m)| (format!("arm.{k}"), m)).collect()));
    }
    let poses = match poses {
        PoseSource::File(p) => load_poses(p)?,
        PoseSource::Auto(n) => auto_poses(*n, &settings.auto)?,
    };
    check_poses(&poses, arm)?;
    if arm.dry_run {
        return Err(CollectError::DryRun(poses.len()));
    }
    let (intr, _) = Intrinsics::load(intrinsics_path)?;
    let mut detector = AprilTagDetector::new(&settings.apriltag)?;
    if let Some(id) = settings.tag_id.filter(|id| *id >= detector.ncodes()) {
        return Err(CollectError::Settings(vec![(
            "tag_id".into(),
            format!("{} has ids 0..{}, not {id}", settings.apriltag.family.name(), detector.ncodes()),
        )]));
    }
    let mut cam =
        crate::camera::open_source(camera).map_err(|source| CollectError::Camera { index: 0, collected: 0, source })?;
    let fmt = cam.format();
    intr.check_size(fmt.width, fmt.height)?;
    let mut client =
        crate::arm::connect(arm, credentials).map_err(|source| CollectError::Arm { index: 0, collected: 0, source })?;
    collect(&mut client, cam.as_mut(), &mut detector, &intr, &poses, arm, &settings.options(Some(out.to_owned())))
}
