//! The calibration poses: `--poses FILE` ([`parse_poses`], [`load_poses`]), `--auto N`
//! ([`auto_poses`]) and the check of every pose before anything moves ([`check_poses`]).

use std::path::{Path, PathBuf};

use nalgebra::{Rotation3, Vector3};
use serde::Deserialize;

use super::{AutoPosesSettings, CollectError, PosesError};
use crate::arm::{ArmSettings, SafetyEnvelope};
use crate::geometry::frames::{Base, KortexPose, Pose, Tool};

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

#[cfg(test)]
mod tests {
    use super::*;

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
}
