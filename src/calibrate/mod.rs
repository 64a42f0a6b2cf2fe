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
//! [`move_checked`]: crate::arm::motion::move_checked
//! [`parse_samples`]: crate::geometry::handeye::parse_samples
//!
//! Files: `settings.rs` (`[calibrate.collect]`), `poses.rs` (the pose list), `detector.rs`
//! (the detector boundary), `collect.rs` (the loop and the CLI entry), `quality.rs` (per-view
//! checks), `output.rs` (the report and the samples file); the errors are here.

pub mod apriltag;
pub mod pnp;
pub mod render;

mod collect;
mod detector;
mod output;
mod poses;
mod quality;
mod settings;

use std::path::PathBuf;

pub use apriltag::{AprilTagConfig, AprilTagDetector, TagBits, TagDetection, TagFamily, LIBAPRILTAG};
pub use collect::{collect, run_collect};
pub use detector::{FakeTargetDetector, TargetDetector};
pub use output::{write_samples, CollectReport, CollectedSample, SkippedPose};
pub use pnp::{solve_planar_pnp, tag_corners, PnpSolution};
pub use poses::{auto_poses, check_poses, load_poses, parse_poses, PoseSource};
pub use quality::{ambiguity, select};
pub use settings::{AutoPosesSettings, CollectOptions, CollectSettings};

use crate::arm::ArmError;
use crate::camera::CameraError;
use crate::geometry::frames::{Base, Pose, Tool};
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
