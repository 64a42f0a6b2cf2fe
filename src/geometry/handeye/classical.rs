//! The classical AX = XB solvers: Tsai–Lenz and Park–Martin (rotation, then translation
//! by least squares) and Daniilidis (dual quaternions), each in two passes so that
//! motions near 180° take the representation that agrees with the first estimate.

use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix3, Quaternion, Rotation3, Translation3, UnitQuaternion, Vector3, Vector4,
};

use super::Motions;
use crate::geometry::GeometryError;

pub(super) fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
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
pub(super) fn tsai(a: &[Isometry3<f64>], b: &[Isometry3<f64>]) -> Result<Isometry3<f64>, GeometryError> {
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
pub(super) fn park(a: &[Isometry3<f64>], b: &[Isometry3<f64>]) -> Result<Isometry3<f64>, GeometryError> {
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
pub(super) fn daniilidis(a: &[Isometry3<f64>], b: &[Isometry3<f64>]) -> Result<Isometry3<f64>, GeometryError> {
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
