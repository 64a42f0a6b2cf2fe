//! What `calibrate collect` produced: the report ([`CollectReport`], its samples and
//! skipped poses, printed or as JSON) and the samples file ([`write_samples`]).

use std::fmt;
use std::path::Path;

use serde::Serialize;

use super::CollectError;
use crate::geometry::frames::KortexPose;
use crate::geometry::handeye::SampleRecord;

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
