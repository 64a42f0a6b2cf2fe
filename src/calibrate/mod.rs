//! Hand-eye sample collection: `graspd calibrate collect`.
//!
//! For each arm pose: move through the safety envelope ([`move_checked`]), wait to
//! settle, take a frame exposed after the arrival, find the AprilTag ([`apriltag`]),
//! solve its pose from the four corners ([`pnp`]), read the measured arm pose and record
//! a sample. Views without a usable detection are skipped with the reason. The samples
//! file is the one `graspd calibrate solve` reads ([`parse_samples`]); it is rewritten
//! after every sample, so a fault half-way keeps what was collected.
//!
//! Wiring in main.rs (sketch):
//! ```text
//! graspd calibrate collect --config F (--poses FILE | --auto N) --out samples.json [--json]
//!     let poses = match (poses_file, auto) { (Some(f), None) => PoseSource::File(f), (None, Some(n)) => PoseSource::Auto(n), … };
//!     let report = run_collect(&cfg.arm, &cfg.arm.credentials(password), &cfg.camera,
//!                              &cfg.geometry.intrinsics_path, &cfg.collect, &poses, &out)?;
//!     println!("{}", if json { serde_json::to_string(&report)? } else { report.to_string() });
//! ```
//!
//! [`parse_samples`]: crate::geometry::handeye::parse_samples

pub mod apriltag;
pub mod pnp;
pub mod render;

use std::collections::VecDeque;
use std::fmt;
use std::path::{Path, PathBuf};
use std::time::Duration;

use image::GrayImage;
use nalgebra::{Rotation3, Vector2, Vector3};
use serde::{Deserialize, Serialize};

pub use apriltag::{AprilTagConfig, AprilTagDetector, TagBits, TagDetection, TagFamily, LIBAPRILTAG};
pub use pnp::{solve_planar_pnp, tag_corners, PnpSolution};

use crate::arm::motion::move_checked;
use crate::arm::{Arm, ArmCredentials, ArmError, ArmSettings, SafetyEnvelope};
use crate::camera::{CameraError, CameraSettings, FrameSource};
use crate::geometry::frames::{Base, KortexPose, Pose, Tool};
use crate::geometry::handeye::SampleRecord;
use crate::geometry::intrinsics::{Intrinsics, UndistortCriteria};
use crate::geometry::GeometryError;

/// Errors of `calibrate collect`. A view without a tag is not an error (it is skipped).
#[derive(Debug, thiserror::Error)]
pub enum CollectError {
    #[error("invalid collect settings: {}", .0.iter().map(|(k, m)| format!("{k}: {m}")).collect::<Vec<_>>().join("; "))]
    Settings(Vec<(String, String)>),
    /// The detector failed (a NULL from libapriltag, an image it cannot search): the text says which.
    #[error("AprilTag library: {0}")]
    AprilTag(String),
    /// libapriltag could not be loaded, or lacks a symbol (`symbol` is `None` for the library itself).
    #[error("AprilTag library: {}", apriltag_load_message(.symbol.as_deref(), .source))]
    AprilTagLoad {
        symbol: Option<String>,
        #[source]
        source: libloading::Error,
    },
    #[error("poses file {path}: {source}")]
    PosesFile {
        path: PathBuf,
        #[source]
        source: PosesError,
    },
    #[error("calibration pose {index} ({pose}) is refused by the safety envelope: {reason}; nothing was moved")]
    OutsideEnvelope { index: usize, pose: Pose<Base, Tool>, reason: String },
    #[error("calibration poses: {0}")]
    BadPoses(String),
    #[error("arm at pose {index} ({collected} samples kept): {source}")]
    Arm { index: usize, collected: usize, source: ArmError },
    #[error("camera at pose {index} ({collected} samples kept): {source}")]
    Camera { index: usize, collected: usize, source: CameraError },
    #[error("arm settings have dry_run = true; collecting needs real motion (the poses were checked: {0} accepted)")]
    DryRun(usize),
    #[error(transparent)]
    Geometry(#[from] GeometryError),
    #[error("cannot write {path}: {source}")]
    Write { path: PathBuf, source: std::io::Error },
}

fn apriltag_load_message(symbol: Option<&str>, e: &libloading::Error) -> String {
    match symbol {
        None => format!("{e} (install Debian's libapriltag3: apt-get install libapriltag3)"),
        Some(name) => format!("{} lacks {name}: {e}", apriltag::LIBAPRILTAG),
    }
}

/// Why a poses file (see [`parse_poses`]) was refused.
#[derive(Debug, thiserror::Error)]
pub enum PosesError {
    #[error(transparent)]
    Io(#[from] std::io::Error),
    /// The whole file as one JSON document (`line` is `None`), or one JSON Lines line.
    #[error("{}{source}", line.map(|l| format!("line {l}: ")).unwrap_or_default())]
    Json {
        line: Option<usize>,
        #[source]
        source: serde_json::Error,
    },
    #[error("no poses")]
    Empty,
    #[error("pose {index} has a non-finite value")]
    NonFinite {
        index: usize,
        #[source]
        source: GeometryError,
    },
}

// ------------------------------------------------------------------------ settings

/// Where `--auto N` puts the camera: on a spherical cap above the target, tool z axis
/// pointing at it (a wrist camera looks roughly along tool z), turned about that axis.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct AutoPosesSettings {
    /// The target's position in the base frame, metres.
    pub centre_m: [f64; 3],
    /// Tool distance from the centre, metres.
    pub distance_m: f64,
    /// Largest tilt from straight above, degrees.
    pub cap_deg: f64,
    /// Smallest tilt, degrees (a square-on view has the planar flip ambiguity).
    pub min_tilt_deg: f64,
    /// Turn about the viewing axis alternates between −roll, 0, +roll, degrees.
    pub roll_deg: f64,
    /// Tool yaw about base z of the untilted, unrolled pose, degrees.
    pub yaw_deg: f64,
}

impl Default for AutoPosesSettings {
    fn default() -> Self {
        AutoPosesSettings {
            centre_m: [0.5, 0.0, 0.0],
            distance_m: 0.4,
            cap_deg: 30.0,
            min_tilt_deg: 10.0,
            roll_deg: 35.0,
            yaw_deg: 0.0,
        }
    }
}

/// `[calibrate.collect]` (suggested section name).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct CollectSettings {
    pub apriltag: AprilTagConfig,
    /// Side of the tag's black square, metres.
    pub tag_size_m: f64,
    /// Use only this id; without one, exactly one tag must be in view.
    pub tag_id: Option<u32>,
    pub min_decision_margin: f32,
    /// Skip views whose corners reproject worse than this, pixels.
    pub max_reprojection_px: f64,
    /// Skip views where the mirrored planar pose fits nearly as well: its RMS must be at
    /// least this many times the chosen one's (and at least 0.2 px worse).
    pub min_flip_ratio: f64,
    /// Wait after each move before taking the frame, seconds.
    pub settle_s: f64,
    pub frame_timeout_s: f64,
    /// Frames exposed before the arrival that may be discarded before giving up.
    pub max_stale_frames: u32,
    /// The measured pose before and after the capture must agree this well.
    pub max_capture_motion_mm: f64,
    pub max_capture_motion_deg: f64,
    pub auto: AutoPosesSettings,
}

impl Default for CollectSettings {
    fn default() -> Self {
        CollectSettings {
            apriltag: AprilTagConfig::default(),
            tag_size_m: 0.08,
            tag_id: None,
            min_decision_margin: 30.0,
            max_reprojection_px: 1.0,
            min_flip_ratio: 1.5,
            settle_s: 1.0,
            frame_timeout_s: 2.0,
            max_stale_frames: 30,
            max_capture_motion_mm: 0.5,
            max_capture_motion_deg: 0.05,
            auto: AutoPosesSettings::default(),
        }
    }
}

impl CollectSettings {
    /// (key path relative to the section, message) for every invalid field.
    pub fn validate(&self) -> Vec<(String, String)> {
        let mut e: Vec<(String, String)> =
            self.apriltag.validate().into_iter().map(|(k, m)| (format!("apriltag.{k}"), m)).collect();
        let mut push = |k: &str, m: String| e.push((k.to_owned(), m));
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !pos(self.tag_size_m) || self.tag_size_m > 1.0 {
            push("tag_size_m", format!("{} m must be in (0, 1] (metres, not millimetres)", self.tag_size_m));
        }
        if !(self.min_decision_margin.is_finite() && self.min_decision_margin >= 0.0) {
            push("min_decision_margin", format!("{} must be ≥ 0", self.min_decision_margin));
        }
        if !pos(self.max_reprojection_px) {
            push("max_reprojection_px", format!("{} px must be > 0", self.max_reprojection_px));
        }
        if !(self.min_flip_ratio.is_finite() && self.min_flip_ratio >= 1.0) {
            push("min_flip_ratio", format!("{} must be ≥ 1", self.min_flip_ratio));
        }
        if !(self.settle_s.is_finite() && (0.0..=60.0).contains(&self.settle_s)) {
            push("settle_s", format!("{} s must be in [0, 60]", self.settle_s));
        }
        if !pos(self.frame_timeout_s) || self.frame_timeout_s > 60.0 {
            push("frame_timeout_s", format!("{} s must be in (0, 60]", self.frame_timeout_s));
        }
        if !pos(self.max_capture_motion_mm) {
            push("max_capture_motion_mm", format!("{} must be > 0", self.max_capture_motion_mm));
        }
        if !pos(self.max_capture_motion_deg) {
            push("max_capture_motion_deg", format!("{} must be > 0", self.max_capture_motion_deg));
        }
        if !(1..=10_000).contains(&self.max_stale_frames) {
            push("max_stale_frames", format!("{} must be in 1..=10000", self.max_stale_frames));
        }
        let a = &self.auto;
        if a.centre_m.iter().any(|v| !v.is_finite()) {
            push("auto.centre_m", "must be finite".into());
        }
        if !pos(a.distance_m) || a.distance_m > 2.0 {
            push("auto.distance_m", format!("{} m must be in (0, 2]", a.distance_m));
        }
        if !(a.cap_deg.is_finite() && a.cap_deg > 0.0 && a.cap_deg <= 75.0) {
            push("auto.cap_deg", format!("{}° must be in (0, 75]", a.cap_deg));
        }
        if !(a.min_tilt_deg.is_finite() && a.min_tilt_deg >= 0.0 && a.min_tilt_deg < a.cap_deg) {
            push("auto.min_tilt_deg", format!("{}° must be in [0, cap_deg)", a.min_tilt_deg));
        }
        if !(a.roll_deg.is_finite() && (0.0..=90.0).contains(&a.roll_deg)) {
            push("auto.roll_deg", format!("{}° must be in [0, 90]", a.roll_deg));
        }
        if !a.yaw_deg.is_finite() {
            push("auto.yaw_deg", "must be finite".into());
        }
        e
    }

    /// The loop's options; `out` is where the samples file is (re)written.
    pub fn options(&self, out: Option<PathBuf>) -> CollectOptions {
        CollectOptions {
            tag_size_m: self.tag_size_m,
            tag_id: self.tag_id,
            max_hamming: self.apriltag.max_hamming,
            min_decision_margin: self.min_decision_margin,
            max_reprojection_px: self.max_reprojection_px,
            min_flip_ratio: self.min_flip_ratio,
            settle: Duration::from_secs_f64(self.settle_s),
            frame_timeout: Duration::from_secs_f64(self.frame_timeout_s),
            max_stale_frames: self.max_stale_frames,
            max_capture_motion_mm: self.max_capture_motion_mm,
            max_capture_motion_deg: self.max_capture_motion_deg,
            undistort: UndistortCriteria::default(),
            out,
        }
    }
}

/// What the collect loop needs (built from [`CollectSettings::options`]).
#[derive(Debug, Clone, PartialEq)]
pub struct CollectOptions {
    pub tag_size_m: f64,
    pub tag_id: Option<u32>,
    pub max_hamming: u32,
    pub min_decision_margin: f32,
    pub max_reprojection_px: f64,
    pub min_flip_ratio: f64,
    pub settle: Duration,
    pub frame_timeout: Duration,
    pub max_stale_frames: u32,
    pub max_capture_motion_mm: f64,
    pub max_capture_motion_deg: f64,
    pub undistort: UndistortCriteria,
    pub out: Option<PathBuf>,
}

// ------------------------------------------------------------------------ detector

/// The calibration-target detector (the hardware-free boundary of the loop).
pub trait TargetDetector {
    /// All tags in a grey image.
    fn detect(&mut self, grey: &GrayImage) -> Result<Vec<TagDetection>, CollectError>;
    fn describe(&self) -> String;
}

impl TargetDetector for AprilTagDetector {
    fn detect(&mut self, grey: &GrayImage) -> Result<Vec<TagDetection>, CollectError> {
        self.detect_grey(grey)
    }
    fn describe(&self) -> String {
        format!("libapriltag {}", self.config().family.name())
    }
}

/// Scripted detector for tests of the loop: each call returns the next list.
pub struct FakeTargetDetector {
    script: VecDeque<Vec<TagDetection>>,
    pub calls: usize,
}

impl FakeTargetDetector {
    pub fn new(script: impl IntoIterator<Item = Vec<TagDetection>>) -> Self {
        FakeTargetDetector { script: script.into_iter().collect(), calls: 0 }
    }
}

impl TargetDetector for FakeTargetDetector {
    fn detect(&mut self, _grey: &GrayImage) -> Result<Vec<TagDetection>, CollectError> {
        self.calls += 1;
        self.script
            .pop_front()
            .ok_or_else(|| CollectError::AprilTag(format!("fake detector: script exhausted at call {}", self.calls)))
    }
    fn describe(&self) -> String {
        "fake detector".into()
    }
}

// ------------------------------------------------------------------------ poses

/// `--poses FILE` or `--auto N`.
#[derive(Debug, Clone, PartialEq)]
pub enum PoseSource {
    File(PathBuf),
    Auto(usize),
}

/// Parses a poses file: JSON Lines of Kortex poses `{"x":…,"y":…,"z":…,"theta_x":…,
/// "theta_y":…,"theta_z":…}` (m, deg), a JSON array of them, or `{"poses": [...]}`.
pub fn parse_poses(text: &str) -> Result<Vec<Pose<Base, Tool>>, PosesError> {
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Doc {
        poses: Vec<KortexPose>,
    }
    let t = text.trim_start();
    let list: Vec<KortexPose> = if t.starts_with('[') {
        serde_json::from_str(text).map_err(|source| PosesError::Json { line: None, source })?
    } else if t.starts_with('{')
        && serde_json::from_str::<serde_json::Value>(text).is_ok_and(|v| v.get("poses").is_some())
    {
        serde_json::from_str::<Doc>(text).map_err(|source| PosesError::Json { line: None, source })?.poses
    } else {
        let mut out = Vec::new();
        for (ln, line) in text.lines().enumerate() {
            let l = line.trim();
            if l.is_empty() || l.starts_with('#') {
                continue;
            }
            out.push(serde_json::from_str(l).map_err(|source| PosesError::Json { line: Some(ln + 1), source })?);
        }
        out
    };
    if list.is_empty() {
        return Err(PosesError::Empty);
    }
    list.iter()
        .enumerate()
        .map(|(index, k)| k.to_pose().map_err(|source| PosesError::NonFinite { index, source }))
        .collect()
}

pub fn load_poses(path: &Path) -> Result<Vec<Pose<Base, Tool>>, CollectError> {
    let file_err = |source| CollectError::PosesFile { path: path.to_owned(), source };
    let text = std::fs::read_to_string(path).map_err(|e| file_err(PosesError::Io(e)))?;
    parse_poses(&text).map_err(file_err)
}

/// `n` tool poses on a spherical cap around `auto.centre_m`, tool z pointing at the
/// centre. Tilts spread area-uniformly over [min_tilt, cap], azimuths by the golden
/// angle and rolls cycle −roll, 0, +roll, so that the motions between poses turn about
/// many different axes (the solver refuses near-parallel ones).
pub fn auto_poses(n: usize, auto: &AutoPosesSettings) -> Result<Vec<Pose<Base, Tool>>, CollectError> {
    if n < 3 {
        return Err(CollectError::BadPoses(format!(
            "--auto {n}: hand-eye calibration needs at least 3 poses (10–15 recommended)"
        )));
    }
    let c = Vector3::from(auto.centre_m);
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    let (lo, hi) = (auto.min_tilt_deg.to_radians(), auto.cap_deg.to_radians());
    let (c_lo, c_hi) = (lo.cos(), hi.cos());
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        // Uniform in cos(tilt) is uniform in area on the cap.
        let f = (k as f64 + 0.5) / n as f64;
        let tilt = (c_lo + (c_hi - c_lo) * f).acos();
        let az = k as f64 * golden + auto.yaw_deg.to_radians();
        let dir = Vector3::new(tilt.sin() * az.cos(), tilt.sin() * az.sin(), tilt.cos());
        let p = c + dir * auto.distance_m;
        let z = -dir; // tool z looks at the centre
                      // Keep tool x close to the yawed base x so the wrist turns little between poses.
        let yaw = auto.yaw_deg.to_radians();
        let xref = Vector3::new(yaw.cos(), yaw.sin(), 0.0);
        let x0 = (xref - z * z.dot(&xref)).normalize();
        let roll = auto.roll_deg.to_radians() * ((k % 3) as f64 - 1.0);
        let x = Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(z), roll) * x0;
        let y = z.cross(&x);
        let r = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[x, y, z]));
        out.push(Pose::<Base, Tool>::from_parts(r, p));
    }
    Ok(out)
}

/// Every pose against the envelope and the rotation-diversity rule, before anything moves.
pub fn check_poses(poses: &[Pose<Base, Tool>], settings: &ArmSettings) -> Result<(), CollectError> {
    if poses.is_empty() {
        return Err(CollectError::BadPoses("no poses".into()));
    }
    let env = SafetyEnvelope::from_settings(settings);
    for (index, p) in poses.iter().enumerate() {
        env.check_pose(p).map_err(|v| CollectError::OutsideEnvelope { index, pose: *p, reason: v.to_string() })?;
    }
    if poses.len() >= 3 {
        let rots: Vec<Rotation3<f64>> = poses.iter().map(|p| p.rotation()).collect();
        let mut axes = Vec::new();
        for i in 0..rots.len() {
            for j in (i + 1)..rots.len() {
                if let Some((ax, ang)) = (rots[j].inverse() * rots[i]).axis_angle() {
                    if ang.to_degrees() >= 2.0 {
                        axes.push(ax.into_inner());
                    }
                }
            }
        }
        let mut spread: f64 = 0.0;
        for i in 0..axes.len() {
            for j in (i + 1)..axes.len() {
                spread = spread.max(axes[i].dot(&axes[j]).abs().min(1.0).acos().to_degrees());
            }
        }
        if spread < 10.0 {
            return Err(CollectError::BadPoses(format!(
                "the poses rotate about (nearly) one axis only (axis spread {spread:.1}°); hand-eye calibration needs rotations about two axes"
            )));
        }
    }
    Ok(())
}

// ------------------------------------------------------------------------ the loop

/// One recorded sample.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CollectedSample {
    pub index: usize,
    pub commanded: KortexPose,
    pub measured: KortexPose,
    pub tag_id: u32,
    pub decision_margin: f32,
    pub reprojection_rms_px: f64,
    /// RMS of the mirrored planar pose, if it is a distinct minimum.
    pub flip_rms_px: Option<f64>,
    pub distance_m: f64,
    pub frame_sequence: u32,
    #[serde(skip)]
    pub record: SampleRecord,
}

/// A pose that gave no sample.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SkippedPose {
    pub index: usize,
    pub commanded: KortexPose,
    pub reason: String,
}

/// What `calibrate collect` did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CollectReport {
    pub poses: usize,
    pub samples: Vec<CollectedSample>,
    pub skipped: Vec<SkippedPose>,
    pub out: Option<String>,
    /// At least 3 samples: `calibrate solve` can run.
    pub enough_for_solve: bool,
}

impl CollectReport {
    /// The records in the samples-file format.
    pub fn records(&self) -> Vec<SampleRecord> {
        self.samples.iter().map(|s| s.record.clone()).collect()
    }
}

impl fmt::Display for CollectReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "{} of {} poses gave a sample", self.samples.len(), self.poses)?;
        for s in &self.samples {
            writeln!(
                f,
                "  pose {}: tag {} at {:.3} m, margin {:.0}, reprojection {:.3} px{}",
                s.index,
                s.tag_id,
                s.distance_m,
                s.decision_margin,
                s.reprojection_rms_px,
                s.flip_rms_px.map(|f| format!(" (mirrored pose {f:.3} px)")).unwrap_or_default()
            )?;
        }
        for s in &self.skipped {
            writeln!(f, "  pose {} skipped: {}", s.index, s.reason)?;
        }
        if let Some(o) = &self.out {
            writeln!(f, "samples written to {o}")?;
        }
        if !self.enough_for_solve {
            writeln!(f, "fewer than 3 samples: not enough for `graspd calibrate solve`")?;
        }
        Ok(())
    }
}

/// Writes `{"samples": [...]}` (what [`crate::geometry::handeye::parse_samples`] reads), atomically.
pub fn write_samples(path: &Path, records: &[SampleRecord]) -> Result<(), CollectError> {
    #[derive(Serialize)]
    struct Doc<'a> {
        samples: &'a [SampleRecord],
    }
    let text = serde_json::to_string_pretty(&Doc { samples: records }).expect("samples serialise");
    let tmp = path.with_extension("json.tmp");
    let werr = |source| CollectError::Write { path: path.to_owned(), source };
    std::fs::write(&tmp, text + "\n").map_err(werr)?;
    std::fs::rename(&tmp, path).map_err(werr)
}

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

/// Why a planar pose cannot be trusted: the mirrored tilt explains the corners almost
/// as well (planar PnP's two-solution ambiguity: a marker seen square-on flips between them;
/// docs/sources.md).
pub fn ambiguity(sol: &PnpSolution, opts: &CollectOptions) -> Option<String> {
    let alt = sol.alternative_rms_px?;
    (alt < opts.min_flip_ratio * sol.rms_px || alt < sol.rms_px + 0.2).then(|| {
        format!("pose ambiguous (the mirrored tilt fits with {alt:.3} px vs {:.3} px); tilt the camera more against the tag", sol.rms_px)
    })
}

/// Picks the calibration tag among the detections, or says why none qualifies.
pub fn select(dets: &[TagDetection], opts: &CollectOptions) -> Result<TagDetection, String> {
    let ids: Vec<u32> = dets.iter().map(|d| d.id).collect();
    let wanted: Vec<&TagDetection> = match opts.tag_id {
        Some(id) => dets.iter().filter(|d| d.id == id).collect(),
        None => dets.iter().collect(),
    };
    let d = match (wanted.as_slice(), opts.tag_id) {
        ([], None) => return Err("no tag detected".into()),
        ([], Some(id)) => return Err(format!("tag {id} not detected (seen: {ids:?})")),
        ([one], _) => **one,
        (_, None) => return Err(format!("several tags in view ({ids:?}) and no tag_id configured")),
        (many, Some(id)) => {
            return Err(format!("tag {id} detected {} times; the id must be unique in view", many.len()))
        }
    };
    if d.hamming > opts.max_hamming {
        return Err(format!("tag {}: {} corrected bits (max {})", d.id, d.hamming, opts.max_hamming));
    }
    if d.decision_margin < opts.min_decision_margin {
        return Err(format!(
            "tag {}: decision margin {:.1} below {:.1} (poor contrast or blur)",
            d.id, d.decision_margin, opts.min_decision_margin
        ));
    }
    Ok(d)
}

/// Change between two measured poses: (mm, degrees).
fn pose_change(a: &Pose<Base, Tool>, b: &Pose<Base, Tool>) -> (f64, f64) {
    let d = a.inverse() * *b;
    // The quaternion's angle: Rotation3::angle is NaN within round-off of the identity.
    (d.translation().norm() * 1000.0, d.isometry().rotation.angle().to_degrees())
}

// ------------------------------------------------------------------------ CLI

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_bad_values_are_named() {
        assert!(CollectSettings::default().validate().is_empty());
        let s = CollectSettings {
            tag_size_m: 80.0,
            settle_s: -1.0,
            apriltag: AprilTagConfig { quad_decimate: 0.5, ..Default::default() },
            ..Default::default()
        };
        let keys: Vec<String> = s.validate().into_iter().map(|(k, _)| k).collect();
        assert_eq!(keys, ["apriltag.quad_decimate", "tag_size_m", "settle_s"]);
        let t: CollectSettings =
            toml::from_str("tag_size_m = 0.05\ntag_id = 3\n[apriltag]\nfamily = \"tag25h9\"\n[auto]\ncap_deg = 40\n")
                .unwrap();
        assert_eq!((t.tag_id, t.apriltag.family, t.auto.cap_deg), (Some(3), TagFamily::Tag25h9, 40.0));
        assert!(toml::from_str::<CollectSettings>("tag_size = 1\n").is_err());
    }

    #[test]
    fn poses_files_in_three_shapes() {
        let jsonl = "{\"x\":0.5,\"y\":0,\"z\":0.4,\"theta_x\":180,\"theta_y\":0,\"theta_z\":90}\n\n# comment\n{\"x\":0.4,\"y\":0.1,\"z\":0.3,\"theta_x\":170,\"theta_y\":10,\"theta_z\":0}\n";
        let a = parse_poses(jsonl).unwrap();
        assert_eq!(a.len(), 2);
        assert!((KortexPose::from_pose(&a[0]).theta_z - 90.0).abs() < 1e-9);
        let arr = "[{\"x\":0.5,\"y\":0,\"z\":0.4,\"theta_x\":180,\"theta_y\":0,\"theta_z\":90}]";
        assert_eq!(parse_poses(arr).unwrap().len(), 1);
        let doc = "{\"poses\":[{\"x\":0.5,\"y\":0,\"z\":0.4,\"theta_x\":180,\"theta_y\":0,\"theta_z\":90}]}";
        assert_eq!(parse_poses(doc).unwrap().len(), 1);
        assert!(parse_poses("{\"x\":0.5}").unwrap_err().to_string().contains("line 1"));
        assert!(parse_poses("").is_err());
        assert!(
            parse_poses("{\"x\":0.5,\"y\":0,\"z\":0.4,\"theta_x\":180,\"theta_y\":0,\"theta_z\":90,\"w\":1}").is_err()
        );
    }

    #[test]
    fn auto_poses_look_at_the_centre_and_pass_the_envelope() {
        let auto = AutoPosesSettings::default();
        let poses = auto_poses(12, &auto).unwrap();
        assert_eq!(poses.len(), 12);
        check_poses(&poses, &ArmSettings::default()).unwrap();
        let c = Vector3::from(auto.centre_m);
        for p in &poses {
            let q = p;
            let to_c = (c - q.translation()).normalize();
            let z = q.rotation() * Vector3::z();
            assert!(z.dot(&to_c) > 1.0 - 1e-9, "tool z must point at the centre");
            assert!(((c - q.translation()).norm() - auto.distance_m).abs() < 1e-9);
            let tilt = (-z).dot(&Vector3::z()).acos().to_degrees();
            assert!(tilt >= auto.min_tilt_deg - 1e-9 && tilt <= auto.cap_deg + 1e-9, "{tilt}");
        }
        assert!(auto_poses(2, &auto).is_err());
    }

    #[test]
    fn envelope_and_diversity_are_checked_before_anything() {
        let s = ArmSettings::default();
        let mut poses = auto_poses(5, &AutoPosesSettings::default()).unwrap();
        poses[3] = poses[3].with_translation(Vector3::new(0.5, 0.0, 2.0));
        match check_poses(&poses, &s) {
            Err(CollectError::OutsideEnvelope { index: 3, .. }) => {}
            other => panic!("{other:?}"),
        }
        // Pure yaw changes: one rotation axis.
        let same_axis: Vec<Pose<Base, Tool>> = (0..5).map(|k| Pose::top_down(0.5, 0.0, 0.3, 0.3 * k as f64)).collect();
        assert!(matches!(check_poses(&same_axis, &s), Err(CollectError::BadPoses(_))));
    }

    fn det(id: u32, hamming: u32, margin: f32) -> TagDetection {
        TagDetection { id, hamming, decision_margin: margin, center_px: [0.0; 2], corners_px: [[0.0; 2]; 4] }
    }

    #[test]
    fn selection_reasons() {
        let mut o = CollectSettings::default().options(None);
        assert_eq!(select(&[], &o).unwrap_err(), "no tag detected");
        assert!(select(&[det(1, 0, 80.0), det(2, 0, 80.0)], &o).unwrap_err().contains("several tags"));
        assert!(select(&[det(1, 0, 10.0)], &o).unwrap_err().contains("decision margin"));
        assert!(select(&[det(1, 2, 80.0)], &o).unwrap_err().contains("corrected bits"));
        o.tag_id = Some(2);
        assert_eq!(select(&[det(1, 0, 80.0), det(2, 0, 80.0)], &o).unwrap().id, 2);
        assert!(select(&[det(1, 0, 80.0)], &o).unwrap_err().contains("tag 2 not detected"));
    }
}
