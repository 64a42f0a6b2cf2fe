//! Pose of a planar target from its image corners (planar PnP).
//!
//! Undistort the corners (converged, [`Intrinsics::undistort`]), fit the homography
//! plane → normalised image by DLT, decompose it into R, t, then minimise the pixel
//! reprojection error (through the full distortion model) with Levenberg–Marquardt.
//! A planar target seen nearly square-on has a second, mirrored minimum (Schweighofer & Pinz
//! 2006, docs/sources.md; easy_handeye's "flip"); both are refined and the better one is kept, with the other's
//! error reported so that a caller can refuse ambiguous views.

use nalgebra::{DMatrix, Matrix3, Rotation3, SMatrix, SVector, Unit, UnitQuaternion, Vector2, Vector3};

use crate::geometry::frames::{Camera, Pose, Target};
use crate::geometry::intrinsics::{Intrinsics, UndistortCriteria};
use crate::geometry::GeometryError;

/// A solved target pose.
#[derive(Debug, Clone, Copy)]
pub struct PnpSolution {
    pub cam_t_target: Pose<Camera, Target>,
    /// RMS reprojection error of the corners, pixels.
    pub rms_px: f64,
    /// RMS error of the other (mirrored) local minimum, pixels; close to `rms_px` means
    /// the view cannot tell the two tilts apart. `None` when refining from the mirrored
    /// start came back to the same pose (no second minimum).
    pub alternative_rms_px: Option<f64>,
}

/// The four corners of a square tag of side `size_m` in the target frame (z = 0),
/// in libapriltag's corner order: tag-image (−1,1), (1,1), (1,−1), (−1,−1) in units of
/// half the black square (measured on rendered tags; `tests/geometry_collect.rs`).
/// Target frame: origin at the tag centre, x along the tag image's columns, y along its
/// rows, z = x × y into the tag (away from a viewer who reads it).
pub fn tag_corners(size_m: f64) -> [Vector2<f64>; 4] {
    let s = size_m / 2.0;
    [Vector2::new(-s, s), Vector2::new(s, s), Vector2::new(s, -s), Vector2::new(-s, -s)]
}

/// Solves for cam_T_target from ≥ 4 points on the target's z = 0 plane and their pixels.
pub fn solve_planar_pnp(
    intr: &Intrinsics,
    object: &[Vector2<f64>],
    pixels: &[Vector2<f64>],
    crit: &UndistortCriteria,
) -> Result<PnpSolution, GeometryError> {
    if object.len() != pixels.len() || object.len() < 4 {
        return Err(GeometryError::BadArgument(format!(
            "planar PnP needs ≥ 4 point pairs, got {} object / {} image points",
            object.len(),
            pixels.len()
        )));
    }
    if object.iter().chain(pixels).any(|p| !p.x.is_finite() || !p.y.is_finite()) {
        return Err(GeometryError::BadArgument("planar PnP: a point is not finite".into()));
    }
    let normalised: Vec<Vector2<f64>> = pixels.iter().map(|p| intr.undistort(*p, crit)).collect::<Result<_, _>>()?;
    let h = homography(object, &normalised)?;
    let (r0, t0) = decompose(&h)?;
    let first = refine(intr, object, pixels, r0, t0);
    // The mirrored candidate: reflect the plane normal about the line of sight.
    let (r1, t1) = (first.0, first.1);
    let n = r1 * Vector3::z();
    let v = t1.normalize();
    let n2 = v * (2.0 * v.dot(&n)) - n;
    let flip = Rotation3::rotation_between(&n, &n2).unwrap_or_else(|| {
        Rotation3::from_axis_angle(&Unit::new_normalize(v.cross(&Vector3::x()).normalize()), std::f64::consts::PI)
    });
    let second = refine(intr, object, pixels, flip * r1, t1);
    // Within half a degree and a millimetre it is the same answer, however flat the valley.
    let same = quat_angle(&(first.0.inverse() * second.0)) < 0.5f64.to_radians() && (first.1 - second.1).norm() < 1e-3;
    let (best, other) = if second.2 < first.2 { (second, first) } else { (first, second) };
    let (r, t, rms) = best;
    if !rms.is_finite() || t.z <= 0.0 {
        return Err(GeometryError::BadArgument("planar PnP did not converge to a pose in front of the camera".into()));
    }
    let alternative_rms_px = if same || !other.2.is_finite() || other.1.z <= 0.0 { None } else { Some(other.2) };
    Ok(PnpSolution { cam_t_target: Pose::from_parts(r, t), rms_px: rms, alternative_rms_px })
}

/// Rotation angle via the quaternion: `Rotation3::angle` takes acos of the trace and
/// returns NaN for rotations within round-off of the identity.
fn quat_angle(r: &Rotation3<f64>) -> f64 {
    UnitQuaternion::from_rotation_matrix(r).angle()
}

/// DLT homography (X, Y) → (x′, y′), with the object points scaled to unit size so the
/// system is well conditioned.
fn homography(object: &[Vector2<f64>], img: &[Vector2<f64>]) -> Result<Matrix3<f64>, GeometryError> {
    let scale = object.iter().map(|p| p.norm()).fold(0.0, f64::max);
    if scale <= 0.0 {
        return Err(GeometryError::BadArgument("planar PnP: all object points coincide".into()));
    }
    let n = object.len();
    // At least 9 rows so that the SVD returns the full 9×9 right factor.
    let rows = (2 * n).max(9);
    let mut a = DMatrix::<f64>::zeros(rows, 9);
    for (i, (o, m)) in object.iter().zip(img).enumerate() {
        let (x, y) = (o.x / scale, o.y / scale);
        let (u, v) = (m.x, m.y);
        let r = 2 * i;
        a.row_mut(r).copy_from_slice(&[x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y, -u]);
        a.row_mut(r + 1).copy_from_slice(&[0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y, -v]);
    }
    let svd = a.svd(false, true);
    let vt = svd.v_t.ok_or_else(|| GeometryError::BadArgument("planar PnP: SVD failed".into()))?;
    let (k, _) =
        svd.singular_values
            .iter()
            .enumerate()
            .fold((0, f64::INFINITY), |acc, (i, s)| if *s < acc.1 { (i, *s) } else { acc });
    let hv = vt.row(k);
    let mut h = Matrix3::new(hv[0], hv[1], hv[2], hv[3], hv[4], hv[5], hv[6], hv[7], hv[8]);
    // Undo the object scaling: H · diag(1/s, 1/s, 1).
    let d = Matrix3::from_diagonal(&Vector3::new(1.0 / scale, 1.0 / scale, 1.0));
    h *= d;
    Ok(h)
}

/// H ∝ [r1 r2 t] for a plane at z = 0.
fn decompose(h: &Matrix3<f64>) -> Result<(Rotation3<f64>, Vector3<f64>), GeometryError> {
    let h1 = h.column(0).into_owned();
    let h2 = h.column(1).into_owned();
    let h3 = h.column(2).into_owned();
    let norm = (h1.norm() + h2.norm()) / 2.0;
    if norm < 1e-12 {
        return Err(GeometryError::BadArgument("planar PnP: degenerate homography (collinear corners?)".into()));
    }
    let mut lambda = 1.0 / norm;
    if h3.z * lambda < 0.0 {
        lambda = -lambda; // the target is in front of the camera
    }
    let r1 = h1 * lambda;
    let r2 = h2 * lambda;
    let r3 = r1.cross(&r2);
    let m = Matrix3::from_columns(&[r1, r2, r3]);
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let dsign = (u * vt).determinant().signum();
    let r = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, dsign)) * vt;
    Ok((Rotation3::from_matrix_unchecked(r), h3 * lambda))
}

fn residuals(
    intr: &Intrinsics,
    object: &[Vector2<f64>],
    pixels: &[Vector2<f64>],
    r: &Rotation3<f64>,
    t: &Vector3<f64>,
) -> Option<Vec<f64>> {
    let mut out = Vec::with_capacity(2 * object.len());
    for (o, px) in object.iter().zip(pixels) {
        let pc = r * Vector3::new(o.x, o.y, 0.0) + t;
        let p = intr.project(&pc)?;
        out.push(p.x - px.x);
        out.push(p.y - px.y);
    }
    Some(out)
}

fn rms(res: &[f64]) -> f64 {
    (res.iter().map(|v| v * v).sum::<f64>() / (res.len() / 2) as f64).sqrt()
}

/// Levenberg–Marquardt on (δω, δt): R = exp(δω)·R, t = t + δt. Numerical Jacobian
/// (central differences): 6 unknowns, 8 residuals for a tag, so cost does not matter.
fn refine(
    intr: &Intrinsics,
    object: &[Vector2<f64>],
    pixels: &[Vector2<f64>],
    r0: Rotation3<f64>,
    t0: Vector3<f64>,
) -> (Rotation3<f64>, Vector3<f64>, f64) {
    let apply = |r: &Rotation3<f64>, t: &Vector3<f64>, d: &SVector<f64, 6>| -> (Rotation3<f64>, Vector3<f64>) {
        (Rotation3::from_scaled_axis(Vector3::new(d[0], d[1], d[2])) * r, t + Vector3::new(d[3], d[4], d[5]))
    };
    let (mut r, mut t) = (r0, t0);
    let Some(mut res) = residuals(intr, object, pixels, &r, &t) else { return (r, t, f64::INFINITY) };
    let mut cost: f64 = res.iter().map(|v| v * v).sum();
    let mut mu = 1e-3;
    let m = res.len();
    for _ in 0..100 {
        let mut jac = DMatrix::<f64>::zeros(m, 6);
        let mut ok = true;
        for k in 0..6 {
            let hstep = if k < 3 { 1e-7 } else { 1e-7 * t.norm().max(1e-3) };
            let mut d = SVector::<f64, 6>::zeros();
            d[k] = hstep;
            let (rp, tp) = apply(&r, &t, &d);
            let (rm, tm) = apply(&r, &t, &(-d));
            match (residuals(intr, object, pixels, &rp, &tp), residuals(intr, object, pixels, &rm, &tm)) {
                (Some(a), Some(b)) => {
                    for i in 0..m {
                        jac[(i, k)] = (a[i] - b[i]) / (2.0 * hstep);
                    }
                }
                _ => ok = false,
            }
        }
        if !ok {
            break;
        }
        let jt = jac.transpose();
        let jtj: SMatrix<f64, 6, 6> = (&jt * &jac).fixed_view::<6, 6>(0, 0).into_owned();
        let g: SVector<f64, 6> = (&jt * DMatrix::from_column_slice(m, 1, &res)).fixed_view::<6, 1>(0, 0).into_owned();
        if g.amax() < 1e-12 {
            break;
        }
        let mut improved = false;
        for _ in 0..20 {
            let mut a = jtj;
            for k in 0..6 {
                a[(k, k)] += mu * jtj[(k, k)].max(1e-12);
            }
            let Some(step) = a.cholesky().map(|c| c.solve(&(-g))) else {
                mu *= 10.0;
                continue;
            };
            let (rn, tn) = apply(&r, &t, &step);
            if let Some(rn_res) = residuals(intr, object, pixels, &rn, &tn) {
                let c: f64 = rn_res.iter().map(|v| v * v).sum();
                if c <= cost {
                    let small = step.norm() < 1e-14 || cost - c < 1e-18 * cost.max(1e-30);
                    r = rn;
                    t = tn;
                    res = rn_res;
                    cost = c;
                    mu = (mu / 10.0).max(1e-12);
                    improved = !small;
                    break;
                }
            }
            mu *= 10.0;
        }
        if !improved {
            break;
        }
    }
    let rr = Rotation3::from_matrix_eps(r.matrix(), 1e-15, 50, r);
    (rr, t, rms(&res))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::frames::{rot_x, rot_y, rot_z};
    use crate::geometry::intrinsics::Distortion;

    fn intr(dist: Distortion) -> Intrinsics {
        Intrinsics { width: 1280, height: 720, fx: 910.0, fy: 905.0, cx: 641.5, cy: 358.2, skew: 0.0, dist }
    }

    fn project_all(i: &Intrinsics, pose: &Pose<Camera, Target>, obj: &[Vector2<f64>]) -> Vec<Vector2<f64>> {
        obj.iter()
            .map(|o| i.project(&(pose.rotation() * Vector3::new(o.x, o.y, 0.0) + pose.translation())).unwrap())
            .collect()
    }

    #[test]
    fn exact_corners_recover_the_pose_with_distortion() {
        let i = intr(Distortion { k1: -0.12, k2: 0.05, p1: 0.001, p2: -0.0008, k3: 0.0 });
        let obj = tag_corners(0.08);
        for (k, (r, t)) in [
            (rot_x(0.5) * rot_y(-0.3) * rot_z(1.0), Vector3::new(0.05, -0.03, 0.45)),
            (rot_x(-0.7) * rot_z(-2.5), Vector3::new(-0.1, 0.08, 0.6)),
            (rot_y(0.9), Vector3::new(0.0, 0.0, 0.3)),
        ]
        .into_iter()
        .enumerate()
        {
            let truth = Pose::<Camera, Target>::from_parts(r, t);
            let px = project_all(&i, &truth, &obj);
            let s = solve_planar_pnp(&i, &obj, &px, &UndistortCriteria::default()).unwrap();
            let d = truth.isometry().inverse() * s.cam_t_target.isometry();
            assert!(
                d.translation.vector.norm() < 1e-9 && d.rotation.angle() < 1e-9,
                "case {k}: {:?} vs {truth:?}",
                s.cam_t_target
            );
            assert!(s.rms_px < 1e-7 && s.alternative_rms_px.is_none_or(|a| a > 1.0), "{:?}", s.alternative_rms_px);
        }
    }

    #[test]
    fn a_small_far_tilted_tag_has_a_mirrored_minimum() {
        // Weak perspective: ±10° tilts project almost alike.
        let i = intr(Distortion::none());
        let obj = tag_corners(0.03);
        let truth =
            Pose::<Camera, Target>::from_parts(rot_x(10f64.to_radians()) * rot_z(0.3), Vector3::new(0.0, 0.0, 1.5));
        let px = project_all(&i, &truth, &obj);
        let s = solve_planar_pnp(&i, &obj, &px, &UndistortCriteria::default()).unwrap();
        let alt = s.alternative_rms_px.expect("a distinct mirrored minimum");
        assert!(s.rms_px < 1e-6 && alt < 0.2, "{} vs {alt}", s.rms_px);
        let opts = crate::calibrate::CollectSettings::default().options(None);
        assert!(crate::calibrate::ambiguity(&s, &opts).unwrap().contains("ambiguous"));
        // The same tag close and strongly tilted is unambiguous.
        let near = Pose::<Camera, Target>::from_parts(rot_x(35f64.to_radians()), Vector3::new(0.0, 0.0, 0.4));
        let s = solve_planar_pnp(
            &i,
            &tag_corners(0.08),
            &project_all(&i, &near, &tag_corners(0.08)),
            &UndistortCriteria::default(),
        )
        .unwrap();
        assert!(crate::calibrate::ambiguity(&s, &opts).is_none(), "{:?}", s.alternative_rms_px);
    }

    #[test]
    fn bad_input_is_refused() {
        let i = intr(Distortion::none());
        let obj = tag_corners(0.08);
        assert!(solve_planar_pnp(&i, &obj[..3], &[Vector2::zeros(); 3], &UndistortCriteria::default()).is_err());
        let px = [Vector2::new(1.0, 1.0), Vector2::new(f64::NAN, 2.0), Vector2::new(3.0, 3.0), Vector2::new(4.0, 1.0)];
        assert!(solve_planar_pnp(&i, &obj, &px, &UndistortCriteria::default()).is_err());
    }
}
