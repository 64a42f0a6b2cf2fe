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

use std::fmt;
use std::path::Path;

use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix3, Matrix6, Quaternion, Rotation3, Translation3, UnitQuaternion, Vector3,
    Vector4, Vector6,
};
use serde::{Deserialize, Serialize};

use super::extrinsics::{utc_now_iso8601, Extrinsics, ExtrinsicsFile, HandEyeSetup, SampleResidual, TransformRepr};
use super::frames::{Base, Camera, KortexPose, Pose, Target, Tool};
use super::GeometryError;

/// A motion must rotate at least this much for its axis to count in the degeneracy check.
const MIN_MOTION_DEG: f64 = 2.0;
/// The rotation axes of the motions must spread at least this much (OpenCV: "2 motions
/// with non parallel rotation axes").
const MIN_AXIS_SPREAD_DEG: f64 = 5.0;
/// Translations above this look like millimetres, not metres (no arm's reach is 5 m).
const MAX_PLAUSIBLE_TRANSLATION_M: f64 = 5.0;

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

fn measurements(samples: &[HandEyeSample], setup: HandEyeSetup) -> Result<(Motions, Motions), GeometryError> {
    if samples.len() < 3 {
        return Err(GeometryError::HandEyeDegenerate(format!(
            "{} samples; at least 3 are required (10–15 with rotations about two axes recommended)",
            samples.len()
        )));
    }
    let hg = samples
        .iter()
        .map(|s| match setup {
            HandEyeSetup::EyeInHand => *s.base_t_gripper.isometry(),
            HandEyeSetup::EyeToHand => s.base_t_gripper.isometry().inverse(),
        })
        .collect();
    let hc = samples.iter().map(|s| *s.cam_t_target.isometry()).collect();
    Ok((hg, hc))
}

fn check_plausible_units(samples: &[HandEyeSample]) -> Result<(), GeometryError> {
    for (i, s) in samples.iter().enumerate() {
        let tc = s.cam_t_target.translation().norm();
        let tg = s.base_t_gripper.translation().norm();
        if tc > MAX_PLAUSIBLE_TRANSLATION_M || tg > MAX_PLAUSIBLE_TRANSLATION_M {
            return Err(GeometryError::HandEyeDegenerate(format!(
                "sample {i}: translation of {:.1} m is implausible; is the board (or the pose) in millimetres? graspd needs metres",
                tc.max(tg)
            )));
        }
    }
    Ok(())
}

/// The most motions the classical solvers take: all pairs of up to 100 samples. Every
/// solver is linear in the motions, and all pairs of n samples are n²/2 of them.
const MAX_MOTIONS: usize = 4950;

/// Relative motions between samples: every pair while that is at most [`MAX_MOTIONS`];
/// beyond, each sample with the next m samples (cyclically), so that every sample is in 2m
/// motions and the total stays near the cap. The refinement still uses every sample.
fn motions(hg: &[Isometry3<f64>], hc: &[Isometry3<f64>]) -> (Motions, Motions) {
    let n = hg.len();
    let pairs: Vec<(usize, usize)> = if n * n.saturating_sub(1) / 2 <= MAX_MOTIONS {
        (0..n).flat_map(|i| ((i + 1)..n).map(move |j| (i, j))).collect()
    } else {
        let m = (MAX_MOTIONS / n).max(1);
        (0..n).flat_map(|i| (1..=m).map(move |k| (i, (i + k) % n))).collect()
    };
    pairs.iter().map(|&(i, j)| (hg[j].inverse() * hg[i], hc[j] * hc[i].inverse())).unzip()
}

/// Largest angle between two of the lines `axes` (unit vectors, sign ignored), or at
/// least `threshold_deg` when some pair reaches it. A double sweep (the line farthest from
/// the first, then the one farthest from that) settles every well-spread set in two linear
/// passes; only sets that fail it are compared pair by pair.
fn axis_spread_deg(axes: &[Vector3<f64>], threshold_deg: f64) -> f64 {
    let angle = |u: &Vector3<f64>, v: &Vector3<f64>| u.dot(v).abs().min(1.0).acos().to_degrees();
    // Index of the axis farthest from axes[from], and its angle.
    let farthest = |from: usize| {
        (0..axes.len())
            .map(|i| (angle(&axes[from], &axes[i]), i))
            .fold((0.0, from), |b, x| if x.0 > b.0 { x } else { b })
    };
    if axes.is_empty() {
        return 0.0;
    }
    let (_, far) = farthest(0);
    let (sweep, _) = farthest(far);
    if sweep >= threshold_deg {
        return sweep;
    }
    let mut spread: f64 = sweep;
    for i in 0..axes.len() {
        for j in (i + 1)..axes.len() {
            spread = spread.max(angle(&axes[i], &axes[j]));
        }
    }
    spread
}

fn check_degenerate(a: &[Isometry3<f64>]) -> Result<(), GeometryError> {
    let axes: Vec<Vector3<f64>> = a
        .iter()
        .filter_map(|m| m.rotation.axis_angle())
        .filter(|(_, ang)| ang.to_degrees() >= MIN_MOTION_DEG)
        .map(|(ax, _)| ax.into_inner())
        .collect();
    if axes.len() < 2 {
        return Err(GeometryError::HandEyeDegenerate(format!(
            "the gripper rotates less than {MIN_MOTION_DEG}° between (almost) all samples; rotation cannot be observed"
        )));
    }
    let spread = axis_spread_deg(&axes, MIN_AXIS_SPREAD_DEG);
    if spread < MIN_AXIS_SPREAD_DEG {
        return Err(GeometryError::HandEyeDegenerate(format!(
            "all motions rotate about nearly the same axis (spread {spread:.2}° < {MIN_AXIS_SPREAD_DEG}°); \
             add poses that rotate the gripper about a second axis"
        )));
    }
    Ok(())
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Least-squares solve of a stacked system via SVD.
fn lstsq(m: DMatrix<f64>, rhs: DVector<f64>, what: &str) -> Result<DVector<f64>, GeometryError> {
    m.svd(true, true)
        .solve(&rhs, 1e-12)
        .map_err(|e| GeometryError::HandEyeDegenerate(format!("{what}: least-squares solve failed ({e})")))
}

/// Translation given the rotation: (R_A − I)·t = R_X·t_B − t_A, stacked.
fn solve_translation(
    a: &[Isometry3<f64>],
    b: &[Isometry3<f64>],
    rx: &Rotation3<f64>,
) -> Result<Vector3<f64>, GeometryError> {
    let k = a.len();
    let mut m = DMatrix::zeros(3 * k, 3);
    let mut rhs = DVector::zeros(3 * k);
    for (i, (ai, bi)) in a.iter().zip(b).enumerate() {
        let ra = ai.rotation.to_rotation_matrix().into_inner() - Matrix3::identity();
        m.fixed_view_mut::<3, 3>(3 * i, 0).copy_from(&ra);
        let r = rx * bi.translation.vector - ai.translation.vector;
        rhs.fixed_rows_mut::<3>(3 * i).copy_from(&r);
    }
    let t = lstsq(m, rhs, "translation")?;
    Ok(Vector3::new(t[0], t[1], t[2]))
}

/// Motions rotating more than this have an ill-defined axis sign under noise (θ about u
/// vs 2π − θ about −u), so the first pass of each method leaves them out and the second
/// pass takes the representation that agrees with the first estimate.
const AMBIGUOUS_ANGLE_DEG: f64 = 170.0;

/// The motions whose A and B both rotate less than [`AMBIGUOUS_ANGLE_DEG`]; all of them
/// if fewer than three remain.
fn unambiguous(a: &[Isometry3<f64>], b: &[Isometry3<f64>]) -> (Motions, Motions) {
    let lim = AMBIGUOUS_ANGLE_DEG.to_radians();
    let (fa, fb): (Vec<_>, Vec<_>) = a
        .iter()
        .zip(b)
        .filter(|(x, y)| x.rotation.angle() < lim && y.rotation.angle() < lim)
        .map(|(x, y)| (*x, *y))
        .unzip();
    if fa.len() < 3 {
        (a.to_vec(), b.to_vec())
    } else {
        (fa, fb)
    }
}

/// Tsai & Lenz 1989 (OpenCV's `calibrateHandEyeTsai`), in two passes. Tsai solves for
/// tan(θ_X/2)·axis, which diverges as X's rotation nears 180° — as a downward-looking
/// eye-to-hand camera's does. So the second pass solves A′X′ = X′B for the small
/// correction X′ to the first estimate R1 (A′ = R1ᵀ·A·R1), far from that singularity.
fn tsai(a: &[Isometry3<f64>], b: &[Isometry3<f64>]) -> Result<Isometry3<f64>, GeometryError> {
    let rot =
        |m: &[Isometry3<f64>]| -> Vec<Rotation3<f64>> { m.iter().map(|x| x.rotation.to_rotation_matrix()).collect() };
    let (a1, b1) = unambiguous(a, b);
    let r1 = tsai_rotation(&rot(&a1), &rot(&b1), false)?;
    let a2: Vec<Rotation3<f64>> = rot(a).iter().map(|ra| r1.inverse() * ra * r1).collect();
    let r2 = tsai_rotation(&a2, &rot(b), true)?;
    let r = r1 * r2;
    let t = solve_translation(a, b, &r)?;
    Ok(Isometry3::from_parts(Translation3::from(t), UnitQuaternion::from_rotation_matrix(&r)))
}

/// Tsai's rotation step. `align`: X is near identity, so pick for B the axis sign that
/// agrees with A's.
fn tsai_rotation(a: &[Rotation3<f64>], b: &[Rotation3<f64>], align: bool) -> Result<Rotation3<f64>, GeometryError> {
    // Modified Rodrigues vector 2·sin(θ/2)·axis.
    let pvec = |r: &Rotation3<f64>| -> Vector3<f64> {
        match r.axis_angle() {
            Some((ax, ang)) => ax.into_inner() * (2.0 * (ang / 2.0).sin()),
            None => Vector3::zeros(),
        }
    };
    let k = a.len();
    let mut m = DMatrix::zeros(3 * k, 3);
    let mut rhs = DVector::zeros(3 * k);
    for (i, (ra, rb)) in a.iter().zip(b).enumerate() {
        let pg = pvec(ra);
        let mut pc = pvec(rb);
        if align && pg.dot(&pc) < 0.0 {
            pc = -pc; // the same rotation written as 2π − θ about −axis
        }
        m.fixed_view_mut::<3, 3>(3 * i, 0).copy_from(&skew(&(pg + pc)));
        rhs.fixed_rows_mut::<3>(3 * i).copy_from(&(pc - pg));
    }
    let s = lstsq(m, rhs, "Tsai rotation")?;
    let pp = Vector3::new(s[0], s[1], s[2]);
    let p = pp * (2.0 / (1.0 + pp.norm_squared()).sqrt());
    let n2 = p.norm_squared();
    let r = Matrix3::identity() * (1.0 - n2 / 2.0) + (p * p.transpose() + skew(&p) * (4.0 - n2).max(0.0).sqrt()) * 0.5;
    Ok(Rotation3::from_matrix_eps(&r, 1e-15, 100, Rotation3::identity()))
}

/// Park & Martin 1994: the rotation that best maps the log vectors β_i of B onto α_i of
/// A (R = (MᵀM)^{−½}Mᵀ, computed as the polar factor via SVD with a det = +1 guard).
/// Second pass: near-180° motions enter with the log that agrees with the first estimate.
fn park(a: &[Isometry3<f64>], b: &[Isometry3<f64>]) -> Result<Isometry3<f64>, GeometryError> {
    let (a1, b1) = unambiguous(a, b);
    let r1 = park_rotation(&a1, &b1, None)?;
    let r = park_rotation(a, b, Some(&r1))?;
    let t = solve_translation(a, b, &r)?;
    Ok(Isometry3::from_parts(Translation3::from(t), UnitQuaternion::from_rotation_matrix(&r)))
}

fn park_rotation(
    a: &[Isometry3<f64>],
    b: &[Isometry3<f64>],
    reference: Option<&Rotation3<f64>>,
) -> Result<Rotation3<f64>, GeometryError> {
    let mut h = Matrix3::zeros();
    for (ai, bi) in a.iter().zip(b) {
        let alpha = ai.rotation.scaled_axis();
        let mut beta = bi.rotation.scaled_axis();
        if let Some(r) = reference {
            let th = beta.norm();
            if th > 1e-12 && alpha.dot(&(r * beta)) < 0.0 {
                beta = -beta / th * (2.0 * std::f64::consts::PI - th);
            }
        }
        h += alpha * beta.transpose();
    }
    let svd = h.svd(true, true);
    let (u, vt) = match (svd.u, svd.v_t) {
        (Some(u), Some(vt)) => (u, vt),
        _ => return Err(GeometryError::HandEyeDegenerate("Park: SVD failed".into())),
    };
    let d = (u * vt).determinant().signum();
    Ok(Rotation3::from_matrix_unchecked(u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * vt))
}

/// Daniilidis 1999: X as a unit dual quaternion from the 2-D null space of the stacked
/// screw-congruence equations. Each motion's quaternions need matching signs (q and −q
/// are the same rotation); "scalar part ≥ 0" fails for motions near 180°, so a first pass
/// without those fixes X's rotation and the second pass signs every B to agree with it.
fn daniilidis(a: &[Isometry3<f64>], b: &[Isometry3<f64>]) -> Result<Isometry3<f64>, GeometryError> {
    let (a1, b1) = unambiguous(a, b);
    let x1 = daniilidis_solve(&a1, &b1, None)?;
    daniilidis_solve(a, b, Some(x1.rotation.quaternion()))
}

fn daniilidis_solve(
    a: &[Isometry3<f64>],
    b: &[Isometry3<f64>],
    reference: Option<&Quaternion<f64>>,
) -> Result<Isometry3<f64>, GeometryError> {
    // Dual quaternion (real, dual) of an isometry with the real part's sign given.
    let dq = |m: &Isometry3<f64>, r: Quaternion<f64>| -> (Quaternion<f64>, Quaternion<f64>) {
        let t = m.translation.vector;
        (r, Quaternion::new(0.0, t.x, t.y, t.z) * r * 0.5)
    };
    let k = a.len();
    let mut t = DMatrix::zeros(6 * k, 8);
    for (i, (ai, bi)) in a.iter().zip(b).enumerate() {
        let mut ra = *ai.rotation.quaternion();
        if ra.w < 0.0 {
            ra = -ra;
        }
        let mut rb = *bi.rotation.quaternion();
        let flip = match reference {
            // a·q = q·b must hold: take the sign of b that satisfies it better.
            Some(q) => (ra * q - q * rb).norm() > (ra * q + q * rb).norm(),
            None => rb.w < 0.0,
        };
        if flip {
            rb = -rb;
        }
        let (qa, qa_d) = dq(ai, ra);
        let (qb, qb_d) = dq(bi, rb);
        let (av, bv, adv, bdv) = (qa.imag(), qb.imag(), qa_d.imag(), qb_d.imag());
        let r0 = 6 * i;
        t.fixed_view_mut::<3, 1>(r0, 0).copy_from(&(av - bv));
        t.fixed_view_mut::<3, 3>(r0, 1).copy_from(&skew(&(av + bv)));
        t.fixed_view_mut::<3, 1>(r0 + 3, 0).copy_from(&(adv - bdv));
        t.fixed_view_mut::<3, 3>(r0 + 3, 1).copy_from(&skew(&(adv + bdv)));
        t.fixed_view_mut::<3, 1>(r0 + 3, 4).copy_from(&(av - bv));
        t.fixed_view_mut::<3, 3>(r0 + 3, 5).copy_from(&skew(&(av + bv)));
    }
    // Null space via the eigenvectors of TᵀT with the two smallest eigenvalues (SVD of
    // the 8×8 normal matrix keeps the code free of sort-order assumptions).
    let svd = (t.transpose() * &t).svd(true, true);
    let vt = svd.v_t.ok_or_else(|| GeometryError::HandEyeDegenerate("Daniilidis: SVD failed".into()))?;
    let mut order: Vec<usize> = (0..8).collect();
    order.sort_by(|&i, &j| svd.singular_values[i].total_cmp(&svd.singular_values[j]));
    let v1 = vt.row(order[0]).transpose();
    let v2 = vt.row(order[1]).transpose();
    let (u1, w1) = (Vector4::new(v1[0], v1[1], v1[2], v1[3]), Vector4::new(v1[4], v1[5], v1[6], v1[7]));
    let (u2, w2) = (Vector4::new(v2[0], v2[1], v2[2], v2[3]), Vector4::new(v2[4], v2[5], v2[6], v2[7]));
    // q = λ1 u1 + λ2 u2, q' = λ1 w1 + λ2 w2 with q·q' = 0 (a quadratic form in λ) and |q| = 1.
    let (qa, qb, qc) = (u1.dot(&w1), u1.dot(&w2) + u2.dot(&w1), u2.dot(&w2));
    let form = nalgebra::Matrix2::new(qa, qb / 2.0, qb / 2.0, qc);
    let eig = form.symmetric_eigen();
    let (mu, e) = (eig.eigenvalues, eig.eigenvectors);
    let (i_pos, i_neg) = if mu[0] >= mu[1] { (0, 1) } else { (1, 0) };
    let (m1, m2) = (mu[i_pos].max(0.0), (-mu[i_neg]).max(0.0));
    let (e1, e2) = (e.column(i_pos).into_owned(), e.column(i_neg).into_owned());
    let mut best: Option<(f64, nalgebra::Vector2<f64>)> = None;
    for sign in [1.0, -1.0] {
        let mut l = e1 * m2.sqrt() + e2 * (sign * m1.sqrt());
        if l.norm() < 1e-300 {
            l = e1; // both eigenvalues 0: any direction satisfies the constraint
        }
        let l = l.normalize();
        let qn = (u1 * l[0] + u2 * l[1]).norm();
        if best.as_ref().is_none_or(|(b, _)| qn > *b) {
            best = Some((qn, l));
        }
    }
    let (qn, l) = best.expect("two candidates");
    if qn < 1e-9 {
        return Err(GeometryError::HandEyeDegenerate("Daniilidis: no rotation in the null space".into()));
    }
    let l = l / qn;
    let qr = u1 * l[0] + u2 * l[1];
    let qd = w1 * l[0] + w2 * l[1];
    let qr = Quaternion::new(qr[0], qr[1], qr[2], qr[3]);
    let qd = Quaternion::new(qd[0], qd[1], qd[2], qd[3]);
    let tq = qd * qr.conjugate() * 2.0;
    let rot = UnitQuaternion::from_quaternion(qr);
    Ok(Isometry3::from_parts(Translation3::new(tq.i, tq.j, tq.k), rot))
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
fn refine(setup: HandEyeSetup, hg: &[Isometry3<f64>], hc: &[Isometry3<f64>], x0: &Isometry3<f64>) -> Isometry3<f64> {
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

// ---------------------------------------------------------------------------------
// Samples file and `graspd calibrate solve`.

/// One record of the samples file.
///
/// Robot pose: `base_T_gripper` (4×4 row-major, metres) **or** `robot_pose` (Kortex
/// units: metres and degrees, extrinsic XYZ). Target pose in the camera: `cam_T_target`
/// (4×4, metres) **or** `target_rvec` (Rodrigues, radians) + `target_tvec_m` (metres) as
/// solvePnP gives them — convert a board measured in millimetres first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SampleRecord {
    #[serde(rename = "base_T_gripper", default, skip_serializing_if = "Option::is_none")]
    pub base_t_gripper: Option<[[f64; 4]; 4]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robot_pose: Option<KortexPose>,
    #[serde(rename = "cam_T_target", default, skip_serializing_if = "Option::is_none")]
    pub cam_t_target: Option<[[f64; 4]; 4]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_rvec: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_tvec_m: Option<[f64; 3]>,
    /// Free text the collector may record (image file name, …); ignored by the solver.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

impl SampleRecord {
    pub fn to_sample(&self) -> Result<HandEyeSample, String> {
        let base_t_gripper = match (&self.base_t_gripper, &self.robot_pose) {
            (Some(m), None) => Pose::from_rows(m).map_err(|e| format!("base_T_gripper: {e}"))?,
            (None, Some(k)) => k.to_pose().map_err(|e| format!("robot_pose: {e}"))?,
            _ => return Err("give exactly one of base_T_gripper or robot_pose".into()),
        };
        let cam_t_target = match (&self.cam_t_target, &self.target_rvec, &self.target_tvec_m) {
            (Some(m), None, None) => Pose::from_rows(m).map_err(|e| format!("cam_T_target: {e}"))?,
            (None, Some(r), Some(t)) => {
                if r.iter().chain(t).any(|v| !v.is_finite()) {
                    return Err("target_rvec/target_tvec_m has a non-finite value".into());
                }
                Pose::from_parts(Rotation3::from_scaled_axis(Vector3::from(*r)), Vector3::from(*t))
            }
            _ => return Err("give exactly one of cam_T_target or target_rvec + target_tvec_m".into()),
        };
        Ok(HandEyeSample { base_t_gripper, cam_t_target })
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SamplesDoc {
    samples: Vec<SampleRecord>,
}

/// Parses a samples file: a JSON document `{"samples": [record, …]}` or JSON Lines (one
/// record per line; blank lines skipped).
pub fn parse_samples(text: &str) -> Result<Vec<HandEyeSample>, String> {
    // The form is told by the first key, not by whether the whole text parses: a document
    // with one bad value must be reported as that value, not as a JSON Lines record with an
    // unknown field `samples`.
    let records: Vec<(usize, SampleRecord)> = if is_samples_doc(text) {
        let doc: SamplesDoc = parse_json(text, 0)?;
        doc.samples.into_iter().enumerate().collect()
    } else {
        let mut out = Vec::new();
        for (ln, line) in text.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            out.push((ln, parse_json(line, ln)?));
        }
        out
    };
    records
        .iter()
        .enumerate()
        .map(|(k, (ln, r))| r.to_sample().map_err(|e| format!("sample {k} (line/index {}): {e}", ln + 1)))
        .collect()
}

/// Whether `text` is the `{"samples": [...]}` document form (its first key is `samples`).
fn is_samples_doc(text: &str) -> bool {
    text.trim_start().strip_prefix('{').is_some_and(|rest| rest.trim_start().starts_with("\"samples\""))
}

/// Parses JSON whose first line is line `first_line + 1` of the file; an error names the
/// line, the column, the field (`samples[3].cam_T_target[0][2]`) and, for the non-finite
/// literals JSON does not have (`NaN`, `Infinity`), what is wrong with them.
fn parse_json<T: serde::de::DeserializeOwned>(text: &str, first_line: usize) -> Result<T, String> {
    let mut de = serde_json::Deserializer::from_str(text);
    let value = serde_path_to_error::deserialize(&mut de)
        .map_err(|e| (e.path().to_string(), e.into_inner()))
        .and_then(|v| de.end().map(|_| v).map_err(|e| (String::new(), e)));
    value.map_err(|(path, inner)| {
        let (line, col) = (inner.line() + first_line, inner.column());
        let at = text.lines().nth(inner.line().saturating_sub(1)).map(|l| l.chars().skip(col.saturating_sub(1)).collect::<String>()).unwrap_or_default();
        let field = if path.is_empty() || path == "." { String::new() } else { format!(" `{path}`") };
        let literal = ["NaN", "-NaN", "Infinity", "-Infinity", "inf", "-inf", "nan"].into_iter().find(|l| at.starts_with(l));
        match literal {
            Some(l) => format!("line {line} column {col}:{field} is `{l}`: every value of a sample must be a finite number (JSON has no NaN or Infinity)"),
            None => format!("line {line} column {col}:{field} {inner}"),
        }
    })
}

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
    fn samples_file_both_forms() {
        let jsonl = concat!(
            "{\"robot_pose\":{\"x\":0.4,\"y\":0.0,\"z\":0.3,\"theta_x\":180,\"theta_y\":0,\"theta_z\":90},\"target_rvec\":[0,0,0.1],\"target_tvec_m\":[0,0,0.4]}\n",
            "\n",
            "{\"base_T_gripper\":[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]],\"cam_T_target\":[[1,0,0,0],[0,1,0,0],[0,0,1,0.5],[0,0,0,1]],\"note\":\"img_0001.png\"}\n"
        );
        let s = parse_samples(jsonl).unwrap();
        assert_eq!(s.len(), 2);
        assert!((s[0].cam_t_target.translation().z - 0.4).abs() < 1e-15);
        let doc = "{\"samples\":[{\"base_T_gripper\":[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]],\"cam_T_target\":[[1,0,0,0],[0,1,0,0],[0,0,1,0.5],[0,0,0,1]]}]}";
        assert_eq!(parse_samples(doc).unwrap().len(), 1);
        let e = parse_samples("{\"robot_pose\":{\"x\":0,\"y\":0,\"z\":0,\"theta_x\":0,\"theta_y\":0,\"theta_z\":0}}\n")
            .unwrap_err();
        assert!(e.contains("cam_T_target"), "{e}");
        let e = parse_samples("{\"bogus\":1}\n").unwrap_err();
        assert!(e.contains("line 1"), "{e}");
    }

    /// The double sweep agrees with the pairwise maximum, above and below the threshold.
    #[test]
    fn axis_spread_matches_the_pairwise_maximum() {
        let ax = |deg: f64, tilt: f64| {
            Vector3::new(
                deg.to_radians().cos() * tilt.to_radians().cos(),
                deg.to_radians().sin() * tilt.to_radians().cos(),
                tilt.to_radians().sin(),
            )
        };
        let pairwise = |a: &[Vector3<f64>]| {
            let mut m: f64 = 0.0;
            for i in 0..a.len() {
                for j in (i + 1)..a.len() {
                    m = m.max(a[i].dot(&a[j]).abs().min(1.0).acos().to_degrees());
                }
            }
            m
        };
        // Narrow cone (below the threshold): the exact value.
        let narrow: Vec<_> = (0..40).map(|k| ax((k % 7) as f64 * 0.5, (k % 5) as f64 * 0.4)).collect();
        assert!((axis_spread_deg(&narrow, 5.0) - pairwise(&narrow)).abs() < 1e-9);
        // Antiparallel axes are the same line.
        let flipped: Vec<_> = narrow.iter().enumerate().map(|(k, a)| if k % 2 == 0 { -a } else { *a }).collect();
        assert!((axis_spread_deg(&flipped, 5.0) - pairwise(&narrow)).abs() < 1e-9);
        // Wide sets pass at or above the threshold, and 100 000 axes take two linear passes.
        let wide: Vec<_> = (0..100_000).map(|k| ax((k % 90) as f64, (k % 13) as f64)).collect();
        assert!(axis_spread_deg(&wide, 5.0) >= 5.0);
        assert_eq!(axis_spread_deg(&[], 5.0), 0.0);
    }

    /// More samples than all pairs allow: each sample still appears in the motions, whose
    /// count stays at the cap, and small sets keep every pair.
    #[test]
    fn motions_are_capped_and_cover_every_sample() {
        let hs: Vec<Isometry3<f64>> = (0..1000).map(|k| Isometry3::translation(k as f64 * 1e-3, 0.0, 0.0)).collect();
        let (a, b) = motions(&hs, &hs);
        assert!(a.len() <= MAX_MOTIONS && a.len() == b.len() && a.len() >= MAX_MOTIONS - 1000, "{}", a.len());
        let (a, _) = motions(&hs[..100], &hs[..100]);
        assert_eq!(a.len(), 4950);
    }

    /// Issue 15 item 11: a `NaN` literal is reported as what it is, where it is, in both
    /// forms (the document form used to say "unknown field `samples`").
    #[test]
    fn non_finite_literals_are_named_with_field_and_line() {
        let doc = "{\"samples\":[{\"base_T_gripper\":[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]],\"cam_T_target\":[[1,0,0,NaN],[0,1,0,0],[0,0,1,0.5],[0,0,0,1]]}]}";
        let e = parse_samples(doc).unwrap_err();
        assert!(!e.contains("unknown field"), "{e}");
        assert!(e.contains("line 1") && e.contains("`NaN`") && e.contains("samples[0].cam_T_target[0][3]"), "{e}");
        let pretty = "{\n  \"samples\": [\n    {\"robot_pose\": {\"x\": Infinity, \"y\": 0, \"z\": 0, \"theta_x\": 0, \"theta_y\": 0, \"theta_z\": 0}}\n  ]\n}\n";
        let e = parse_samples(pretty).unwrap_err();
        assert!(e.contains("line 3") && e.contains("`Infinity`") && e.contains("samples[0].robot_pose.x"), "{e}");
        let jsonl = "\n{\"robot_pose\":{\"x\":0.4,\"y\":NaN,\"z\":0.3,\"theta_x\":180,\"theta_y\":0,\"theta_z\":90},\"target_rvec\":[0,0,0.1],\"target_tvec_m\":[0,0,0.4]}\n";
        let e = parse_samples(jsonl).unwrap_err();
        assert!(e.contains("line 2") && e.contains("`NaN`") && e.contains("robot_pose.y"), "{e}");
    }

    #[test]
    fn method_names() {
        for m in HandEyeMethod::ALL {
            assert_eq!(HandEyeMethod::parse(m.name()).unwrap(), m);
        }
        assert!(HandEyeMethod::parse("horaud").is_err());
    }
}
