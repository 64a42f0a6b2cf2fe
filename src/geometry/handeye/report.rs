//! `graspd calibrate solve`: read the samples file, solve, write the extrinsics file, and
//! report ([`HandEyeReport`], what `--json` prints).

use std::path::Path;

use serde::Serialize;

use super::{parse_samples, solve_hand_eye, HandEyeMethod};
use crate::geometry::extrinsics::{utc_now_iso8601, ExtrinsicsFile, HandEyeSetup, SampleResidual, TransformRepr};
use crate::geometry::GeometryError;

/// What `graspd calibrate solve --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct HandEyeReport {
    pub setup: HandEyeSetup,
    pub method: HandEyeMethod,
    /// gripper_T_camera (eye-in-hand) or base_T_camera (eye-to-hand), 4×4 row-major, metres.
    pub transform: [[f64; 4]; 4],
    pub samples: usize,
    pub residual_rms_mm: f64,
    pub residual_rms_deg: f64,
    pub residuals: Vec<SampleResidual>,
    pub date: String,
    pub out: String,
}

/// `graspd calibrate solve --samples FILE --setup … [--method …] --out FILE`: reads the
/// samples, solves, writes the extrinsics file and returns the report.
pub fn solve_from_files(
    samples_path: &Path,
    setup: HandEyeSetup,
    method: HandEyeMethod,
    out_path: &Path,
) -> Result<HandEyeReport, GeometryError> {
    let text = std::fs::read_to_string(samples_path)
        .map_err(|e| GeometryError::Io { path: samples_path.to_owned(), source: e })?;
    let samples = parse_samples(&text)
        .map_err(|message| GeometryError::SamplesFile { path: samples_path.to_owned(), message })?;
    let sol = solve_hand_eye(&samples, setup, method)?;
    let date = utc_now_iso8601();
    let mut file = ExtrinsicsFile::new(&sol.extrinsics);
    file.method = Some(method.name().to_owned());
    file.date = Some(date.clone());
    file.samples = Some(samples.len());
    file.residual_rms_mm = Some(sol.rms_mm);
    file.residual_rms_deg = Some(sol.rms_deg);
    file.residuals = sol.residuals.clone();
    debug_assert!(matches!(
        file.gripper_t_camera.as_ref().or(file.base_t_camera.as_ref()),
        Some(TransformRepr::Matrix(_))
    ));
    file.save(out_path)?;
    Ok(HandEyeReport {
        setup,
        method,
        transform: sol.extrinsics.rows(),
        samples: samples.len(),
        residual_rms_mm: sol.rms_mm,
        residual_rms_deg: sol.rms_deg,
        residuals: sol.residuals,
        date,
        out: out_path.display().to_string(),
    })
}
