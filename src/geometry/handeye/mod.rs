//! Hand-eye calibration, AX = XB (OpenCV's calibrateHandEye methods and Tsai & Lenz 1989;
//! docs/sources.md).
//!
//! Samples pair the arm's measured pose base_T_gripper with the target pose cam_T_target
//! from a chessboard/ArUco/AprilTag detector (the detector itself is not in this module).
//! Following OpenCV's `calibrateHandEye`, a motion is built for every pair i < j:
//! A = Hg_j⁻¹·Hg_i, B = Hc_j·Hc_i⁻¹, where Hg = base_T_gripper for eye-in-hand (the
//! unknown X = gripper_T_camera) and Hg = (base_T_gripper)⁻¹ for eye-to-hand (X =
//! base_T_camera); Hc = cam_T_target in both.
//!
//! Methods: Tsai–Lenz and Park–Martin (separable: rotation, then translation by least
//! squares), Daniilidis (dual quaternions, simultaneous), and a joint Levenberg–Marquardt
//! refinement (the default) that starts from the best classical result and minimises the
//! per-sample residual of the implied fixed transform Y = Hg_i·X·Hc_i jointly over X and
//! Y, with rotation weighted by the observed translation/rotation noise ratio. Per sample
//! rather than per pair, every measurement enters once instead of N−1 times.
//!
//! - `motions`: from samples to measurements and pairwise motions, and the checks that
//!   refuse too few samples, millimetres and motions about one axis;
//! - `classical`: the Tsai–Lenz, Park–Martin and Daniilidis solvers;
//! - `refine`: the joint maximum-likelihood refinement (noise model, Levenberg–Marquardt);
//! - `samples`: the samples file ([`SampleRecord`], [`parse_samples`]);
//! - `report`: `graspd calibrate solve` ([`solve_from_files`], [`HandEyeReport`]).
//!
//! This file: the method, the sample and the solution, [`solve_hand_eye`], and the implied
//! fixed transform with each sample's residual.

mod classical;
mod motions;
mod refine;
mod report;
mod samples;

use std::fmt;

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::extrinsics::{Extrinsics, HandEyeSetup, SampleResidual};
use super::frames::{Base, Camera, Pose, Target, Tool};
use super::GeometryError;
use classical::{daniilidis, park, tsai};
use motions::{check_degenerate, check_plausible_units, measurements, motions};
use refine::refine;

pub use report::{solve_from_files, HandEyeReport};
pub use samples::{parse_samples, SampleRecord};

/// A list of rigid transforms (measurements or pairwise motions).
type Motions = Vec<Isometry3<f64>>;

/// The solver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum HandEyeMethod {
    Tsai,
    Park,
    Daniilidis,
    /// Joint nonlinear refinement from the best classical estimate.
    #[default]
    Refined,
}

impl HandEyeMethod {
    pub const ALL: [HandEyeMethod; 4] =
        [HandEyeMethod::Tsai, HandEyeMethod::Park, HandEyeMethod::Daniilidis, HandEyeMethod::Refined];

    /// Parses `tsai`, `park`, `daniilidis` or `refined` (case-insensitive).
    pub fn parse(s: &str) -> Result<Self, GeometryError> {
        match s.to_ascii_lowercase().as_str() {
            "tsai" | "tsai-lenz" | "tsai_lenz" => Ok(HandEyeMethod::Tsai),
            "park" | "park-martin" | "park_martin" => Ok(HandEyeMethod::Park),
            "daniilidis" => Ok(HandEyeMethod::Daniilidis),
            "refined" | "lm" => Ok(HandEyeMethod::Refined),
            _ => Err(GeometryError::BadArgument(format!(
                "hand-eye method {s:?}: expected tsai, park, daniilidis or refined"
            ))),
        }
    }
    pub fn name(&self) -> &'static str {
        match self {
            HandEyeMethod::Tsai => "tsai",
            HandEyeMethod::Park => "park",
            HandEyeMethod::Daniilidis => "daniilidis",
            HandEyeMethod::Refined => "refined",
        }
    }
}

impl fmt::Display for HandEyeMethod {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// One calibration sample.
#[derive(Debug, Clone, Copy)]
pub struct HandEyeSample {
    /// The arm's measured tool pose (forward kinematics / Kortex feedback).
    pub base_t_gripper: Pose<Base, Tool>,
    /// The target's pose in the camera (solvePnP output, **metres**).
    pub cam_t_target: Pose<Camera, Target>,
}

/// A solved calibration.
#[derive(Debug, Clone)]
pub struct HandEyeSolution {
    pub extrinsics: Extrinsics,
    pub method: HandEyeMethod,
    /// The implied fixed transform: base_T_target (eye-in-hand) or gripper_T_target
    /// (eye-to-hand), averaged over the samples.
    pub fixed: Isometry3<f64>,
    pub residuals: Vec<SampleResidual>,
    pub rms_mm: f64,
    pub rms_deg: f64,
}

/// Solves hand-eye calibration for `setup` with `method`.
pub fn solve_hand_eye(
    samples: &[HandEyeSample],
    setup: HandEyeSetup,
    method: HandEyeMethod,
) -> Result<HandEyeSolution, GeometryError> {
    let (hg, hc) = measurements(samples, setup)?;
    check_plausible_units(samples)?;
    let (a, b) = motions(&hg, &hc);
    check_degenerate(&a)?;
    let x = match method {
        HandEyeMethod::Tsai => tsai(&a, &b)?,
        HandEyeMethod::Park => park(&a, &b)?,
        HandEyeMethod::Daniilidis => daniilidis(&a, &b)?,
        HandEyeMethod::Refined => {
            // Start from the classical estimate that best explains the data.
            let mut best: Option<(f64, Isometry3<f64>)> = None;
            for x0 in [tsai(&a, &b), park(&a, &b), daniilidis(&a, &b)].into_iter().flatten() {
                let (_, res) = fixed_and_residuals(&hg, &hc, &x0);
                let c = res.iter().map(|r| r.translation_mm.powi(2) + r.rotation_deg.powi(2)).sum::<f64>();
                if best.as_ref().is_none_or(|(bc, _)| c < *bc) {
                    best = Some((c, x0));
                }
            }
            let (_, x0) = best
                .ok_or_else(|| GeometryError::HandEyeDegenerate("no classical method produced an estimate".into()))?;
            refine(setup, &hg, &hc, &x0)
        }
    };
    let (fixed, residuals) = fixed_and_residuals(&hg, &hc, &x);
    let n = residuals.len() as f64;
    let rms_mm = (residuals.iter().map(|r| r.translation_mm.powi(2)).sum::<f64>() / n).sqrt();
    let rms_deg = (residuals.iter().map(|r| r.rotation_deg.powi(2)).sum::<f64>() / n).sqrt();
    let extrinsics = match setup {
        HandEyeSetup::EyeInHand => Extrinsics::EyeInHand { tool_t_camera: Pose::from_isometry(x) },
        HandEyeSetup::EyeToHand => Extrinsics::EyeToHand { base_t_camera: Pose::from_isometry(x) },
    };
    log::info!(
        "hand-eye {setup:?} with {method}: {} samples, residual rms {rms_mm:.3} mm / {rms_deg:.4}°",
        samples.len()
    );
    Ok(HandEyeSolution { extrinsics, method, fixed, residuals, rms_mm, rms_deg })
}

/// Chordal mean of rotations + mean translation.
fn mean_isometry(ms: &[Isometry3<f64>]) -> Isometry3<f64> {
    let mut rs = Matrix3::zeros();
    let mut t = Vector3::zeros();
    for m in ms {
        rs += m.rotation.to_rotation_matrix().into_inner();
        t += m.translation.vector;
    }
    let rot = Rotation3::from_matrix_eps(&rs, 1e-15, 200, ms[0].rotation.to_rotation_matrix());
    Isometry3::from_parts(Translation3::from(t / ms.len() as f64), UnitQuaternion::from_rotation_matrix(&rot))
}

/// The implied fixed transform Y_i = Hg_i·X·Hc_i, its mean, and each sample's deviation
/// from it: a residual in physical units (mm, degrees) that also exposes swapped inputs.
fn fixed_and_residuals(
    hg: &[Isometry3<f64>],
    hc: &[Isometry3<f64>],
    x: &Isometry3<f64>,
) -> (Isometry3<f64>, Vec<SampleResidual>) {
    let ys: Vec<Isometry3<f64>> = hg.iter().zip(hc).map(|(g, c)| g * x * c).collect();
    let mean = mean_isometry(&ys);
    let res = ys
        .iter()
        .enumerate()
        .map(|(index, y)| SampleResidual {
            index,
            translation_mm: (y.translation.vector - mean.translation.vector).norm() * 1000.0,
            rotation_deg: (mean.rotation.inverse() * y.rotation).angle().to_degrees(),
        })
        .collect();
    (mean, res)
}

/// Rotation and translation error between an estimate and the truth: (degrees, mm).
pub fn pose_error(est: &Isometry3<f64>, truth: &Isometry3<f64>) -> (f64, f64) {
    let d = truth.inverse() * est;
    (d.rotation.angle().to_degrees(), (est.translation.vector - truth.translation.vector).norm() * 1000.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::frames::{rot_x, rot_y, rot_z};

    fn iso(r: Rotation3<f64>, t: [f64; 3]) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), UnitQuaternion::from_rotation_matrix(&r))
    }

    /// Eye-in-hand samples from a known X around a fixed board.
    fn eye_in_hand(x: &Isometry3<f64>) -> Vec<HandEyeSample> {
        let base_t_target = iso(rot_z(0.2), [0.6, 0.05, 0.0]);
        let mut out = Vec::new();
        for k in 0..8 {
            let a = k as f64;
            // Camera ~0.4 m above the board, tilted by up to ~35° about varying axes.
            let r = rot_z(0.7 * a)
                * rot_x(0.5 * (a * 1.3).sin())
                * rot_y(0.5 * (a * 0.7).cos())
                * rot_x(std::f64::consts::PI);
            let base_t_cam = iso(r, [0.6 + 0.05 * (a).sin(), 0.05 * a.cos(), 0.4]);
            let base_t_gripper = base_t_cam * x.inverse();
            let cam_t_target = base_t_cam.inverse() * base_t_target;
            out.push(HandEyeSample {
                base_t_gripper: Pose::from_isometry(base_t_gripper),
                cam_t_target: Pose::from_isometry(cam_t_target),
            });
        }
        out
    }

    #[test]
    fn every_method_recovers_noise_free_eye_in_hand() {
        let x = iso(rot_z(0.3) * rot_x(0.1), [0.03, -0.05, 0.1]);
        let s = eye_in_hand(&x);
        for m in HandEyeMethod::ALL {
            let sol = solve_hand_eye(&s, HandEyeSetup::EyeInHand, m).unwrap();
            let Extrinsics::EyeInHand { tool_t_camera } = sol.extrinsics else { panic!() };
            let (dr, dt) = pose_error(tool_t_camera.isometry(), &x);
            assert!(dr.to_radians() < 1e-9 && dt / 1000.0 < 1e-9, "{m}: {dr}° {dt} mm");
            assert!(sol.rms_mm < 1e-6, "{m}");
        }
    }

    #[test]
    fn too_few_and_degenerate_sets_are_refused() {
        let x = iso(rot_z(0.3), [0.03, -0.05, 0.1]);
        let s = eye_in_hand(&x);
        let e = solve_hand_eye(&s[..2], HandEyeSetup::EyeInHand, HandEyeMethod::Tsai).unwrap_err();
        assert!(e.to_string().contains("at least 3"), "{e}");
        // Rotations about base z only: one axis.
        let base_t_target = iso(rot_z(0.0), [0.6, 0.0, 0.0]);
        let s: Vec<HandEyeSample> = (0..6)
            .map(|k| {
                let base_t_cam = iso(rot_z(0.4 * k as f64) * rot_x(std::f64::consts::PI), [0.6, 0.0, 0.4]);
                HandEyeSample {
                    base_t_gripper: Pose::from_isometry(base_t_cam * x.inverse()),
                    cam_t_target: Pose::from_isometry(base_t_cam.inverse() * base_t_target),
                }
            })
            .collect();
        let e = solve_hand_eye(&s, HandEyeSetup::EyeInHand, HandEyeMethod::Refined).unwrap_err();
        assert!(e.to_string().contains("same axis"), "{e}");
    }

    #[test]
    fn millimetre_boards_are_caught() {
        let x = iso(rot_z(0.3), [0.03, -0.05, 0.1]);
        let mut s = eye_in_hand(&x);
        for smp in &mut s {
            let t = smp.cam_t_target.translation() * 1000.0;
            smp.cam_t_target = Pose::from_parts(smp.cam_t_target.rotation(), t);
        }
        let e = solve_hand_eye(&s, HandEyeSetup::EyeInHand, HandEyeMethod::Park).unwrap_err();
        assert!(e.to_string().contains("millimetres"), "{e}");
    }

    #[test]
    fn method_names() {
        for m in HandEyeMethod::ALL {
            assert_eq!(HandEyeMethod::parse(m.name()).unwrap(), m);
        }
        assert!(HandEyeMethod::parse("horaud").is_err());
    }
}
