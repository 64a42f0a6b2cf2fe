//! The extrinsics file: the hand-eye result every other command reads.
//!
//! ```yaml
//! setup: eye_in_hand            # or eye_to_hand
//! gripper_T_camera:             # eye_in_hand: camera pose in the tool frame
//!   - [1.0, 0.0, 0.0, 0.00]     # 4×4 row-major, metres; maps camera coords → tool coords
//!   - [0.0, 1.0, 0.0, 0.05]
//!   - [0.0, 0.0, 1.0, 0.10]
//!   - [0.0, 0.0, 0.0, 1.0]
//! # base_T_camera: ...          # eye_to_hand: camera pose in the base frame
//! method: refined               # optional: written by `graspd calibrate solve`
//! date: 2026-12-12T09:30:00Z    # optional
//! samples: 15                   # optional
//! residual_rms_mm: 0.4          # optional
//! residual_rms_deg: 0.05        # optional
//! residuals:                    # optional, per sample
//!   - {index: 0, translation_mm: 0.3, rotation_deg: 0.04}
//! ```
//!
//! Instead of the 4×4 the transform may be written as
//! `{translation_m: [x, y, z], quaternion_xyzw: [x, y, z, w]}`. A hand-written file with
//! only `setup` and the transform loads.

use std::path::Path;

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::frames::{Base, Camera, Pose, Tool};
use super::GeometryError;

/// Where the camera is mounted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HandEyeSetup {
    /// Camera on the wrist; the unknown is gripper_T_camera.
    EyeInHand,
    /// Camera fixed in the cell; the unknown is base_T_camera.
    EyeToHand,
}

impl HandEyeSetup {
    /// Parses `eye-in-hand` / `eye_in_hand` / `eye-to-hand` / `eye_to_hand`.
    pub fn parse(s: &str) -> Result<Self, GeometryError> {
        match s.replace('-', "_").as_str() {
            "eye_in_hand" => Ok(HandEyeSetup::EyeInHand),
            "eye_to_hand" => Ok(HandEyeSetup::EyeToHand),
            _ => Err(GeometryError::BadArgument(format!("setup {s:?}: expected eye-in-hand or eye-to-hand"))),
        }
    }
}

/// The camera's mounting transform.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Extrinsics {
    EyeInHand { tool_t_camera: Pose<Tool, Camera> },
    EyeToHand { base_t_camera: Pose<Base, Camera> },
}

impl Extrinsics {
    pub fn setup(&self) -> HandEyeSetup {
        match self {
            Extrinsics::EyeInHand { .. } => HandEyeSetup::EyeInHand,
            Extrinsics::EyeToHand { .. } => HandEyeSetup::EyeToHand,
        }
    }

    /// The transform as a row-major 4×4 (whichever it is).
    pub fn rows(&self) -> [[f64; 4]; 4] {
        match self {
            Extrinsics::EyeInHand { tool_t_camera } => tool_t_camera.to_rows(),
            Extrinsics::EyeToHand { base_t_camera } => base_t_camera.to_rows(),
        }
    }
}

/// One sample's residual in the implied fixed transform (see `handeye::fixed_and_residuals`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SampleResidual {
    pub index: usize,
    pub translation_mm: f64,
    pub rotation_deg: f64,
}

/// A transform as written in the file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum TransformRepr {
    Matrix([[f64; 4]; 4]),
    TranslationQuaternion { translation_m: [f64; 3], quaternion_xyzw: [f64; 4] },
}

impl TransformRepr {
    fn to_pose<A, B>(&self) -> Result<Pose<A, B>, GeometryError> {
        match self {
            TransformRepr::Matrix(rows) => Pose::from_rows(rows),
            TransformRepr::TranslationQuaternion { translation_m: t, quaternion_xyzw: q } => {
                let n = (q.iter().map(|v| v * v).sum::<f64>()).sqrt();
                if !(n.is_finite() && (n - 1.0).abs() < 1e-3) || t.iter().any(|v| !v.is_finite()) {
                    return Err(GeometryError::BadTransform(format!(
                        "quaternion {q:?} has norm {n:.6}; a rotation quaternion needs norm 1"
                    )));
                }
                let uq = UnitQuaternion::from_quaternion(Quaternion::new(q[3], q[0], q[1], q[2]));
                Ok(Pose::from_parts(uq.to_rotation_matrix(), Vector3::new(t[0], t[1], t[2])))
            }
        }
    }
}

/// The file's serde form.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExtrinsicsFile {
    pub setup: HandEyeSetup,
    #[serde(rename = "gripper_T_camera", default, skip_serializing_if = "Option::is_none")]
    pub gripper_t_camera: Option<TransformRepr>,
    #[serde(rename = "base_T_camera", default, skip_serializing_if = "Option::is_none")]
    pub base_t_camera: Option<TransformRepr>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub method: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub date: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub samples: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub residual_rms_mm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub residual_rms_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub residuals: Vec<SampleResidual>,
}

impl ExtrinsicsFile {
    /// The minimal file for a transform.
    pub fn new(ext: &Extrinsics) -> Self {
        let m = Some(TransformRepr::Matrix(ext.rows()));
        let (g, b) = match ext.setup() {
            HandEyeSetup::EyeInHand => (m, None),
            HandEyeSetup::EyeToHand => (None, m),
        };
        ExtrinsicsFile {
            setup: ext.setup(),
            gripper_t_camera: g,
            base_t_camera: b,
            method: None,
            date: None,
            samples: None,
            residual_rms_mm: None,
            residual_rms_deg: None,
            residuals: Vec::new(),
        }
    }

    /// The transform, checked against `setup`.
    pub fn extrinsics(&self) -> Result<Extrinsics, GeometryError> {
        let bad = |m: &str| Err(GeometryError::BadArgument(m.to_owned()));
        match (self.setup, &self.gripper_t_camera, &self.base_t_camera) {
            (HandEyeSetup::EyeInHand, Some(t), None) => Ok(Extrinsics::EyeInHand { tool_t_camera: t.to_pose()? }),
            (HandEyeSetup::EyeToHand, None, Some(t)) => Ok(Extrinsics::EyeToHand { base_t_camera: t.to_pose()? }),
            (HandEyeSetup::EyeInHand, _, _) => bad("setup eye_in_hand needs gripper_T_camera (and no base_T_camera)"),
            (HandEyeSetup::EyeToHand, _, _) => bad("setup eye_to_hand needs base_T_camera (and no gripper_T_camera)"),
        }
    }

    /// Reads and checks an extrinsics file.
    pub fn load(path: &Path) -> Result<(Self, Extrinsics), GeometryError> {
        let text = std::fs::read_to_string(path).map_err(|e| GeometryError::Io { path: path.to_owned(), source: e })?;
        let wrap = |m: String| GeometryError::ExtrinsicsFile { path: path.to_owned(), message: m };
        let file: ExtrinsicsFile = serde_yaml::from_str(&text).map_err(|e| wrap(e.to_string()))?;
        let ext = file.extrinsics().map_err(|e| wrap(e.to_string()))?;
        Ok((file, ext))
    }

    /// Writes the file (YAML).
    pub fn save(&self, path: &Path) -> Result<(), GeometryError> {
        let text = serde_yaml::to_string(self)
            .map_err(|e| GeometryError::ExtrinsicsFile { path: path.to_owned(), message: e.to_string() })?;
        let header = "# graspd hand-eye extrinsics: transforms are 4x4 row-major, metres; A_T_B maps B coords to A.\n";
        std::fs::write(path, format!("{header}{text}"))
            .map_err(|e| GeometryError::Io { path: path.to_owned(), source: e })
    }
}

/// Loads just the transform from an extrinsics file.
pub fn load_extrinsics(path: &Path) -> Result<Extrinsics, GeometryError> {
    ExtrinsicsFile::load(path).map(|(_, e)| e)
}

/// The current UTC time as ISO 8601 (`YYYY-MM-DDThh:mm:ssZ`), without a date crate.
pub fn utc_now_iso8601() -> String {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    iso8601_from_unix(secs)
}

fn iso8601_from_unix(secs: u64) -> String {
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    // Howard Hinnant's civil_from_days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + if m <= 2 { 1 } else { 0 };
    format!("{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z", rem / 3600, (rem % 3600) / 60, rem % 60)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::frames::rot_z;

    #[test]
    fn iso_dates() {
        assert_eq!(iso8601_from_unix(0), "1970-01-01T00:00:00Z");
        assert_eq!(iso8601_from_unix(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(iso8601_from_unix(1_797_075_045), "2026-12-12T11:30:45Z");
    }

    #[test]
    fn setup_names() {
        assert_eq!(HandEyeSetup::parse("eye-in-hand").unwrap(), HandEyeSetup::EyeInHand);
        assert_eq!(HandEyeSetup::parse("eye_to_hand").unwrap(), HandEyeSetup::EyeToHand);
        assert!(HandEyeSetup::parse("eye-on-base").unwrap_err().to_string().contains("eye-in-hand"));
    }

    #[test]
    fn hand_written_minimal_file_loads() {
        let text = "setup: eye_to_hand\nbase_T_camera:\n  - [1, 0, 0, 0.5]\n  - [0, -1, 0, 0.0]\n  - [0, 0, -1, 0.8]\n  - [0, 0, 0, 1]\n";
        let f: ExtrinsicsFile = serde_yaml::from_str(text).unwrap();
        match f.extrinsics().unwrap() {
            Extrinsics::EyeToHand { base_t_camera } => {
                assert_eq!(base_t_camera.translation(), Vector3::new(0.5, 0.0, 0.8))
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn quaternion_form_loads() {
        let text = "setup: eye_in_hand\ngripper_T_camera: {translation_m: [0, 0.05, 0.1], quaternion_xyzw: [0, 0, 0.7071067811865476, 0.7071067811865476]}\n";
        let f: ExtrinsicsFile = serde_yaml::from_str(text).unwrap();
        let Extrinsics::EyeInHand { tool_t_camera } = f.extrinsics().unwrap() else { panic!() };
        assert!(
            (tool_t_camera.rotation().into_inner() - rot_z(std::f64::consts::FRAC_PI_2).into_inner()).abs().max()
                < 1e-12
        );
    }

    #[test]
    fn wrong_key_for_setup_and_typos_are_refused() {
        let text = "setup: eye_in_hand\nbase_T_camera: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n";
        let f: ExtrinsicsFile = serde_yaml::from_str(text).unwrap();
        assert!(f.extrinsics().unwrap_err().to_string().contains("gripper_T_camera"));
        assert!(serde_yaml::from_str::<ExtrinsicsFile>("setup: eye_in_hand\ngripper_T_cam: []\n").is_err());
        let text = "setup: eye_in_hand\ngripper_T_camera: [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n";
        let f: ExtrinsicsFile = serde_yaml::from_str(text).unwrap();
        assert!(f.extrinsics().is_err());
    }

    #[test]
    fn save_load_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("ext.yaml");
        let ext = Extrinsics::EyeToHand { base_t_camera: Pose::from_parts(rot_z(0.3), Vector3::new(0.1, 0.2, 0.9)) };
        let mut f = ExtrinsicsFile::new(&ext);
        f.method = Some("park".into());
        f.residuals.push(SampleResidual { index: 0, translation_mm: 0.1, rotation_deg: 0.01 });
        f.save(&p).unwrap();
        let (f2, ext2) = ExtrinsicsFile::load(&p).unwrap();
        assert_eq!(f2.method.as_deref(), Some("park"));
        let d = (ext.rows().iter().flatten().zip(ext2.rows().iter().flatten()))
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(d < 1e-12, "{d}");
    }
}
