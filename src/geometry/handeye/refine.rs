//! The joint maximum-likelihood refinement over X and the fixed transform Y: per-sample
//! errors as twists, a noise model (robot and target, rotation and translation) whose
//! levels are estimated from the errors, and Levenberg–Marquardt on the whitened errors.

use nalgebra::{DMatrix, DVector, Isometry3, Matrix6, Translation3, UnitQuaternion, Vector3, Vector6};

use super::classical::skew;
use super::fixed_and_residuals;
use crate::geometry::extrinsics::HandEyeSetup;

fn perturb(m: &Isometry3<f64>, d: &[f64]) -> Isometry3<f64> {
    let local = Isometry3::from_parts(
        Translation3::new(d[3], d[4], d[5]),
        UnitQuaternion::from_scaled_axis(Vector3::new(d[0], d[1], d[2])),
    );
    m * local
}

/// Per-sample error E_i = Y⁻¹·Hg_i·X·Hc_i (identity when consistent) as a twist
/// [rotation vector; translation] in E's own (right) frame.
fn sample_error(g: &Isometry3<f64>, c: &Isometry3<f64>, x: &Isometry3<f64>, yi: &Isometry3<f64>) -> Vector6<f64> {
    let e = yi * g * x * c;
    let r = e.rotation.scaled_axis();
    let t = e.translation.vector;
    Vector6::new(r.x, r.y, r.z, t.x, t.y, t.z)
}

/// Whitened residuals W_i·e_i stacked.
fn residual_vector(
    hg: &[Isometry3<f64>],
    hc: &[Isometry3<f64>],
    x: &Isometry3<f64>,
    y: &Isometry3<f64>,
    w: &[Matrix6<f64>],
) -> DVector<f64> {
    let yi = y.inverse();
    let mut r = DVector::zeros(6 * hg.len());
    for (i, (g, c)) in hg.iter().zip(hc).enumerate() {
        r.fixed_rows_mut::<6>(6 * i).copy_from(&(w[i] * sample_error(g, c, x, &yi)));
    }
    r
}

/// Adjoint of an isometry acting on twists (ω, v): the map ξ ↦ ξ' with
/// M·exp(ξ)·M⁻¹ = exp(ξ').
fn adjoint(m: &Isometry3<f64>) -> Matrix6<f64> {
    let r = m.rotation.to_rotation_matrix().into_inner();
    let mut a = Matrix6::zeros();
    a.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    a.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
    a.fixed_view_mut::<3, 3>(3, 0).copy_from(&(skew(&m.translation.vector) * r));
    a
}

/// Noise model of the refinement: independent rotation (rad) and translation (m) noise per
/// axis on the robot pose (in the gripper frame) and on the target pose (in the target frame).
#[derive(Debug, Clone, Copy)]
struct Noise {
    /// ln σ for robot rotation, robot translation, target rotation, target translation.
    ln_sigma: [f64; 4],
}

impl Noise {
    fn sigma(&self, k: usize) -> f64 {
        self.ln_sigma[k].exp()
    }
    fn cov(&self, rot: usize) -> Matrix6<f64> {
        let (r, t) = (self.sigma(rot).powi(2), self.sigma(rot + 1).powi(2));
        Matrix6::from_diagonal(&Vector6::new(r, r, r, t, t, t))
    }
}

/// How robot-pose noise reaches sample i's error: E_i = Y⁻¹·g·N·X·c·(…) puts it through
/// Ad((X·Hc_i)⁻¹) for eye-in-hand; for eye-to-hand Hg is (base_T_gripper)⁻¹, so the noise
/// enters on the left of E and maps through Ad(Y⁻¹) (the lever arm gripper → target).
fn robot_maps(setup: HandEyeSetup, hc: &[Isometry3<f64>], x: &Isometry3<f64>, y: &Isometry3<f64>) -> Vec<Matrix6<f64>> {
    hc.iter()
        .map(|c| match setup {
            HandEyeSetup::EyeInHand => adjoint(&(x * c).inverse()),
            HandEyeSetup::EyeToHand => adjoint(&y.inverse()),
        })
        .collect()
}

/// A_i split by noise component: C_i = σ_rr²·P_i + σ_rt²·Q_i + Σ_target with
/// P_i = A_rot A_rotᵀ and Q_i = A_trans A_transᵀ, so that trying noise levels is cheap.
struct NoiseMaps {
    p: Vec<Matrix6<f64>>,
    q: Vec<Matrix6<f64>>,
}

impl NoiseMaps {
    fn new(maps: &[Matrix6<f64>]) -> Self {
        let split = |a: &Matrix6<f64>, c: usize| {
            let b = a.fixed_view::<6, 3>(0, c).into_owned();
            b * b.transpose()
        };
        NoiseMaps { p: maps.iter().map(|a| split(a, 0)).collect(), q: maps.iter().map(|a| split(a, 3)).collect() }
    }
}

/// Covariances C_i = A_i Σ_robot A_iᵀ + Σ_target.
fn covariances(noise: &Noise, maps: &NoiseMaps) -> Vec<Matrix6<f64>> {
    let (gr, gt) = (noise.sigma(0).powi(2), noise.sigma(1).powi(2));
    let st = noise.cov(2);
    maps.p.iter().zip(&maps.q).map(|(p, q)| p * gr + q * gt + st).collect()
}

/// Negative log-likelihood of the errors under `noise` (up to a constant).
fn nll(noise: &Noise, maps: &NoiseMaps, errs: &[Vector6<f64>]) -> f64 {
    covariances(noise, maps)
        .iter()
        .zip(errs)
        .map(|(c, e)| match c.cholesky() {
            Some(ch) => {
                let ld = 2.0 * ch.l().diagonal().iter().map(|d| d.ln()).sum::<f64>();
                e.dot(&ch.solve(e)) + ld
            }
            None => f64::INFINITY,
        })
        .sum()
}

/// Maximum-likelihood noise levels for the current errors: coordinate search in ln σ.
/// Each σ is kept ≥ 1e-9 so that noise-free data stays well-conditioned.
fn estimate_noise(start: Noise, maps: &NoiseMaps, errs: &[Vector6<f64>]) -> Noise {
    let floor = 1e-9f64.ln();
    let mut n = start;
    let mut best = nll(&n, maps, errs);
    for step in [1.0, 0.3, 0.1, 0.03] {
        for _ in 0..10 {
            let mut moved = false;
            for k in 0..4 {
                for dir in [-1.0, 1.0] {
                    let mut cand = n;
                    cand.ln_sigma[k] = (cand.ln_sigma[k] + dir * step).max(floor);
                    let c = nll(&cand, maps, errs);
                    if c < best {
                        best = c;
                        n = cand;
                        moved = true;
                    }
                }
            }
            if !moved {
                break;
            }
        }
    }
    n
}

/// Joint maximum-likelihood refinement over X and Y: alternates estimating the noise
/// levels (robot and target, rotation and translation) with a Levenberg–Marquardt pass
/// on the whitened per-sample errors. The whitening accounts for the lever arm through
/// which robot rotation noise becomes translation error, which pairwise methods ignore.
pub(super) fn refine(
    setup: HandEyeSetup,
    hg: &[Isometry3<f64>],
    hc: &[Isometry3<f64>],
    x0: &Isometry3<f64>,
) -> Isometry3<f64> {
    let (y0, _) = fixed_and_residuals(hg, hc, x0);
    let (mut x, mut y) = (*x0, y0);
    let errs = |x: &Isometry3<f64>, y: &Isometry3<f64>| -> Vec<Vector6<f64>> {
        let yi = y.inverse();
        hg.iter().zip(hc).map(|(g, c)| sample_error(g, c, x, &yi)).collect()
    };
    // Start: split the observed error equally between robot and target.
    let e0 = errs(&x, &y);
    let n = e0.len() as f64;
    let rms = |a: usize| (e0.iter().map(|e| e.fixed_rows::<3>(a).norm_squared()).sum::<f64>() / (3.0 * n)).sqrt();
    let (sr, st) = ((rms(0) / 2f64.sqrt()).max(1e-9).ln(), (rms(3) / 2f64.sqrt()).max(1e-9).ln());
    let mut noise = Noise { ln_sigma: [sr, st, sr, st] };
    for _ in 0..2 {
        let maps = NoiseMaps::new(&robot_maps(setup, hc, &x, &y));
        noise = estimate_noise(noise, &maps, &errs(&x, &y));
        let whiten: Vec<Matrix6<f64>> = covariances(&noise, &maps)
            .iter()
            .map(|c| {
                c.cholesky()
                    .map(|ch| ch.l().try_inverse().unwrap_or_else(Matrix6::identity))
                    .unwrap_or_else(Matrix6::identity)
            })
            .collect();
        (x, y) = levenberg_marquardt(hg, hc, x, y, &whiten);
    }
    log::debug!(
        "hand-eye refinement noise estimate: robot {:.3}° {:.3} mm, target {:.3}° {:.3} mm",
        noise.sigma(0).to_degrees(),
        noise.sigma(1) * 1e3,
        noise.sigma(2).to_degrees(),
        noise.sigma(3) * 1e3
    );
    x
}

/// Levenberg–Marquardt over X and Y (12 parameters, right perturbations), numeric Jacobian.
fn levenberg_marquardt(
    hg: &[Isometry3<f64>],
    hc: &[Isometry3<f64>],
    mut x: Isometry3<f64>,
    mut y: Isometry3<f64>,
    w: &[Matrix6<f64>],
) -> (Isometry3<f64>, Isometry3<f64>) {
    let mut r = residual_vector(hg, hc, &x, &y, w);
    let mut cost = r.norm_squared();
    let mut lambda = 1e-3;
    let h = 1e-7;
    for _ in 0..100 {
        // Forward differences: the Jacobian only steers the step, the cost decides it.
        let mut j = DMatrix::zeros(r.len(), 12);
        for p in 0..12 {
            let mut d = [0.0; 6];
            d[p % 6] = h;
            let rp = if p < 6 {
                residual_vector(hg, hc, &perturb(&x, &d), &y, w)
            } else {
                residual_vector(hg, hc, &x, &perturb(&y, &d), w)
            };
            j.set_column(p, &((rp - &r) / h));
        }
        let jt = j.transpose();
        let jtj = &jt * &j;
        let g = &jt * &r;
        let mut improved = false;
        for _ in 0..10 {
            let mut a = jtj.clone();
            for k in 0..12 {
                a[(k, k)] += lambda * jtj[(k, k)].max(1e-12);
            }
            let Some(step) = a.cholesky().map(|c| c.solve(&(-&g))) else {
                lambda *= 10.0;
                continue;
            };
            let xn = perturb(&x, &step.as_slice()[0..6]);
            let yn = perturb(&y, &step.as_slice()[6..12]);
            let rn = residual_vector(hg, hc, &xn, &yn, w);
            let cn = rn.norm_squared();
            if cn < cost {
                let small = step.norm() < 1e-13 || (cost - cn) < 1e-15 * cost;
                x = xn;
                y = yn;
                r = rn;
                cost = cn;
                lambda = (lambda / 3.0).max(1e-12);
                improved = !small;
                break;
            }
            lambda *= 4.0;
        }
        if !improved {
            break;
        }
    }
    (x, y)
}
