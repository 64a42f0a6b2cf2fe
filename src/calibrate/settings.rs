//! `[calibrate.collect]` settings: the tag, the quality thresholds, timing and the
//! `--auto N` pose cap; [`CollectSettings::validate`] names every invalid field and
//! [`CollectSettings::options`] turns them into the loop's [`CollectOptions`].

use std::path::PathBuf;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::AprilTagConfig;
use crate::geometry::intrinsics::UndistortCriteria;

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrate::TagFamily;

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
}
