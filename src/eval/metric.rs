//! The grasp-rectangle metric, as VCoT-Grasp's `inference.py` / `eval_cli.py` score it
//! (docs/sources.md).
//!
//! A grasp (x, y, w, h, θ°) in image coordinates (x right, y down) is the rectangle
//! `cv2.boxPoints(((x, y), (w, h), θ))`: the w side (gripper opening) runs along
//! (cos θ, sin θ), the h side (jaw size) perpendicular. IoU is computed exactly by
//! clipping one convex polygon against the other (Sutherland–Hodgman), as VCoT does
//! with `cv2.intersectConvexConvex`; nothing is rasterised. (cv2 works in float32, this
//! in f64, so values agree to ~1e-6.)

use crate::grasp::GraspRect;
use serde::{Deserialize, Serialize};

/// Signed shoelace area (positive for counter-clockwise in x-right/y-up terms).
pub fn signed_area(poly: &[[f64; 2]]) -> f64 {
    let n = poly.len();
    if n < 3 {
        return 0.0;
    }
    (0..n)
        .map(|i| {
            let (a, b) = (poly[i], poly[(i + 1) % n]);
            a[0] * b[1] - b[0] * a[1]
        })
        .sum::<f64>()
        / 2.0
}

/// Clips convex polygon `subject` by convex polygon `clip` (Sutherland–Hodgman); both
/// must have the same, positive, orientation. Returns the intersection polygon.
fn clip_convex(subject: &[[f64; 2]], clip: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let cross = |a: [f64; 2], b: [f64; 2], p: [f64; 2]| (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]);
    let mut out: Vec<[f64; 2]> = subject.to_vec();
    for i in 0..clip.len() {
        if out.is_empty() {
            break;
        }
        let (a, b) = (clip[i], clip[(i + 1) % clip.len()]);
        let input = std::mem::take(&mut out);
        for j in 0..input.len() {
            let (p, q) = (input[j], input[(j + 1) % input.len()]);
            let (dp, dq) = (cross(a, b, p), cross(a, b, q));
            // Inside = left of the edge a→b (or on it).
            if dp >= 0.0 {
                out.push(p);
            }
            if (dp >= 0.0) != (dq >= 0.0) {
                let t = dp / (dp - dq);
                out.push([p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])]);
            }
        }
    }
    out
}

/// Area of the intersection of two convex polygons (any orientation).
pub fn convex_intersection_area(a: &[[f64; 2]], b: &[[f64; 2]]) -> f64 {
    let orient = |p: &[[f64; 2]]| -> Vec<[f64; 2]> {
        let mut v = p.to_vec();
        if signed_area(&v) < 0.0 {
            v.reverse();
        }
        v
    };
    let (a, b) = (orient(a), orient(b));
    if signed_area(&a) <= 0.0 || signed_area(&b) <= 0.0 {
        return 0.0;
    }
    signed_area(&clip_convex(&a, &b)).max(0.0)
}

/// Exact IoU of two grasp rectangles; 0 when either is degenerate or not finite.
pub fn iou(a: &GraspRect, b: &GraspRect) -> f64 {
    if !a.is_finite() || !b.is_finite() {
        return 0.0;
    }
    let inter = convex_intersection_area(&a.corners(), &b.corners());
    let union = a.area() + b.area() - inter;
    if union <= 0.0 {
        return 0.0;
    }
    (inter / union).clamp(0.0, 1.0)
}

/// How a predicted grasp is judged against one ground-truth grasp.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum SuccessRule {
    /// VCoT-Grasp's eval (the published numbers): IoU ≥ 0.25 and min(d, 180 − d) ≤ 30°
    /// with d = |θ1 − θ2|. Correct only for angles in [0, 180]; outside it the formula can
    /// give a negative d and pass (−80° vs 170° passes although they are 70° apart).
    #[default]
    Vcot,
    /// Cornell/Jacquard: IoU > 0.25 (strict) and |((θ1 − θ2 + 90) mod 180) − 90| ≤ 30°.
    ClassicModPi,
}

/// The angle test of `rule` alone.
pub fn angle_ok(a_deg: f64, b_deg: f64, rule: SuccessRule) -> bool {
    match rule {
        SuccessRule::Vcot => {
            let d = (a_deg - b_deg).abs();
            d.min(180.0 - d) <= 30.0
        }
        SuccessRule::ClassicModPi => ((a_deg - b_deg + 90.0).rem_euclid(180.0) - 90.0).abs() <= 30.0,
    }
}

/// Whether `pred` matches `gt` under `rule`.
pub fn success(pred: &GraspRect, gt: &GraspRect, rule: SuccessRule) -> bool {
    if !angle_ok(pred.theta_deg, gt.theta_deg, rule) {
        return false;
    }
    let v = iou(pred, gt);
    match rule {
        SuccessRule::Vcot => v >= 0.25,
        SuccessRule::ClassicModPi => v > 0.25,
    }
}

/// Per-sample success: some ground-truth grasp matches.
pub fn success_any(pred: &GraspRect, gts: &[GraspRect], rule: SuccessRule) -> bool {
    gts.iter().any(|g| success(pred, g, rule))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn r(x: f64, y: f64, w: f64, h: f64, t: f64) -> GraspRect {
        GraspRect::new(x, y, w, h, t)
    }

    #[test]
    fn box_points_order_matches_cv2() {
        // cv2.boxPoints(((10, 20), (40, 10), 0)) = [[-10,25],[-10,15],[30,15],[30,25]]
        let c = r(10.0, 20.0, 40.0, 10.0, 0.0).corners();
        assert_eq!(c, [[-10.0, 25.0], [-10.0, 15.0], [30.0, 15.0], [30.0, 25.0]]);
        // θ = 90°: the w side runs along +y (down on screen).
        let c = r(0.0, 0.0, 40.0, 10.0, 90.0).corners();
        let want = [[-5.0, -20.0], [5.0, -20.0], [5.0, 20.0], [-5.0, 20.0]];
        for (a, b) in c.iter().zip(want) {
            assert!((a[0] - b[0]).abs() < 1e-12 && (a[1] - b[1]).abs() < 1e-12, "{c:?}");
        }
    }

    #[test]
    fn hand_computed_ious() {
        let a = r(50.0, 50.0, 40.0, 20.0, 0.0);
        assert!((iou(&a, &a) - 1.0).abs() < 1e-12);
        // Identical under a 180° turn.
        assert!((iou(&a, &r(50.0, 50.0, 40.0, 20.0, 180.0)) - 1.0).abs() < 1e-12);
        assert_eq!(iou(&a, &r(200.0, 50.0, 40.0, 20.0, 0.0)), 0.0);
        // Shift by half the width: overlap 20×20 = 400, union 800 + 800 − 400.
        assert!((iou(&a, &r(70.0, 50.0, 40.0, 20.0, 0.0)) - 400.0 / 1200.0).abs() < 1e-12);
        // 90° cross of a 40×20 rect: overlap 20×20, union 1600 − 400... IoU = 400 / 1200.
        assert!((iou(&a, &r(50.0, 50.0, 40.0, 20.0, 90.0)) - 400.0 / 1200.0).abs() < 1e-12);
        // A square rotated 45° inside itself: overlap is a regular octagon.
        let s = r(0.0, 0.0, 2.0, 2.0, 0.0);
        let octagon = 8.0 * (2f64.sqrt() - 1.0); // side-2 square ∩ its 45° turn
        assert!(
            (convex_intersection_area(&s.corners(), &r(0.0, 0.0, 2.0, 2.0, 45.0).corners()) - octagon).abs() < 1e-12
        );
        // Touching edges: zero area.
        assert_eq!(iou(&a, &r(90.0, 50.0, 40.0, 20.0, 0.0)), 0.0);
        // Degenerate and non-finite rectangles score 0, never NaN.
        assert_eq!(iou(&r(0.0, 0.0, 0.0, 10.0, 0.0), &r(0.0, 0.0, 0.0, 10.0, 0.0)), 0.0);
        assert_eq!(iou(&a, &r(f64::NAN, 0.0, 1.0, 1.0, 0.0)), 0.0);
    }

    #[test]
    fn thresholds_differ_at_exactly_a_quarter() {
        // IoU exactly 0.25: x-shift s with (40 − s)/(40 + s) = 0.25 → s = 24.
        let a = r(0.0, 0.0, 40.0, 20.0, 10.0);
        let t = 10f64.to_radians();
        let b = r(24.0 * t.cos(), 24.0 * t.sin(), 40.0, 20.0, 10.0);
        assert!((iou(&a, &b) - 0.25).abs() < 1e-12);
        let b_just = r(23.999 * t.cos(), 23.999 * t.sin(), 40.0, 20.0, 10.0);
        assert!(success(&a, &b_just, SuccessRule::Vcot) && success(&a, &b_just, SuccessRule::ClassicModPi));
        let b_out = r(24.001 * t.cos(), 24.001 * t.sin(), 40.0, 20.0, 10.0);
        assert!(!success(&a, &b_out, SuccessRule::Vcot) && !success(&a, &b_out, SuccessRule::ClassicModPi));
    }

    #[test]
    fn wrap_around_angles() {
        for rule in [SuccessRule::Vcot, SuccessRule::ClassicModPi] {
            assert!(angle_ok(175.0, 5.0, rule));
            assert!(angle_ok(0.0, 30.0, rule));
            assert!(!angle_ok(0.0, 31.0, rule));
            assert!(!angle_ok(90.0, 0.0, rule));
            assert!(angle_ok(170.0, 0.0, rule));
        }
        // −80° is 100°, 70° from 170°: the classic rule rejects it, VCoT's formula gives
        // d = 250, min(250, −70) = −70 ≤ 30 and passes (the documented quirk).
        assert!(!angle_ok(-80.0, 170.0, SuccessRule::ClassicModPi));
        assert!(angle_ok(-80.0, 170.0, SuccessRule::Vcot));
        // With square boxes the IoU passes, so only the angle rule decides.
        let gt = r(100.0, 100.0, 20.0, 20.0, 170.0);
        let p = r(100.0, 100.0, 20.0, 20.0, -80.0);
        assert!(iou(&p, &gt) > 0.7);
        assert!(success(&p, &gt, SuccessRule::Vcot));
        assert!(!success(&p, &gt, SuccessRule::ClassicModPi));
    }

    #[test]
    fn success_any_needs_one_match() {
        let p = r(100.0, 100.0, 60.0, 20.0, 40.0);
        let far = r(300.0, 300.0, 60.0, 20.0, 40.0);
        let wrong_angle = r(100.0, 100.0, 60.0, 20.0, 100.0);
        let good = r(102.0, 99.0, 55.0, 22.0, 50.0);
        assert!(!success_any(&p, &[far, wrong_angle], SuccessRule::Vcot));
        assert!(success_any(&p, &[far, wrong_angle, good], SuccessRule::Vcot));
        assert!(!success_any(&p, &[], SuccessRule::ClassicModPi));
    }
}
