//! The exact polygon IoU against a rasterised IoU (the classic metric's approach) on
//! random rectangles: they must agree to the raster's resolution, and the success
//! decisions may differ only near the thresholds.

use super::common;

use common::Rng;
use graspd::eval::metric::{iou, success, SuccessRule};
use graspd::grasp::GraspRect;

/// Point-in-convex-polygon (either orientation), boundary counted inside.
fn inside(poly: &[[f64; 2]; 4], x: f64, y: f64) -> bool {
    let mut sign = 0.0;
    for i in 0..4 {
        let (a, b) = (poly[i], poly[(i + 1) % 4]);
        let c = (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0]);
        if c != 0.0 {
            if sign == 0.0 {
                sign = c.signum();
            } else if c.signum() != sign {
                return false;
            }
        }
    }
    true
}

/// IoU by sampling a grid of `step`-pixel cells over the 416×416 image.
fn raster_iou(a: &GraspRect, b: &GraspRect, step: f64) -> f64 {
    let (pa, pb) = (a.corners(), b.corners());
    let (mut inter, mut union) = (0u64, 0u64);
    // Only the bounding box of both rectangles can contain set pixels.
    let all: Vec<[f64; 2]> = pa.iter().chain(pb.iter()).copied().collect();
    let lo = |k: usize| (all.iter().map(|p| p[k]).fold(f64::INFINITY, f64::min) / step).floor().max(0.0) as usize;
    let hi = |k: usize| {
        ((all.iter().map(|p| p[k]).fold(f64::NEG_INFINITY, f64::max) / step).ceil().min(416.0 / step)) as usize
    };
    for i in lo(1)..hi(1) {
        let y = (i as f64 + 0.5) * step;
        for j in lo(0)..hi(0) {
            let x = (j as f64 + 0.5) * step;
            let (ia, ib) = (inside(&pa, x, y), inside(&pb, x, y));
            inter += (ia && ib) as u64;
            union += (ia || ib) as u64;
        }
    }
    if union == 0 {
        0.0
    } else {
        inter as f64 / union as f64
    }
}

fn random_rect(rng: &mut Rng) -> GraspRect {
    GraspRect::new(
        rng.range(150.0, 266.0),
        rng.range(150.0, 266.0),
        rng.range(20.0, 120.0),
        rng.range(10.0, 60.0),
        rng.range(0.0, 180.0),
    )
}

#[test]
fn exact_iou_agrees_with_rasterised_iou() {
    let mut rng = Rng::new(5);
    let (mut checked, mut near, mut overlapping) = (0, 0, 0);
    for _ in 0..150 {
        let a = random_rect(&mut rng);
        // Often a perturbed copy so that IoU spans the whole range.
        let b = if rng.uniform() < 0.7 {
            GraspRect::new(
                a.x + rng.range(-30.0, 30.0),
                a.y + rng.range(-30.0, 30.0),
                a.w * rng.range(0.6, 1.4),
                a.h * rng.range(0.6, 1.4),
                a.theta_deg + rng.range(-40.0, 40.0),
            )
        } else {
            random_rect(&mut rng)
        };
        let exact = iou(&a, &b);
        let raster = raster_iou(&a, &b, 0.5);
        assert!((exact - raster).abs() < 0.01, "{a:?} {b:?}: exact {exact} raster {raster}");
        if exact > 0.0 {
            overlapping += 1;
        }
        // Decisions: the classic rule with a rasterised IoU vs the same rule exactly.
        for rule in [SuccessRule::Vcot, SuccessRule::ClassicModPi] {
            let exact_ok = success(&a, &b, rule);
            let raster_ok = graspd::eval::metric::angle_ok(a.theta_deg, b.theta_deg, rule)
                && match rule {
                    SuccessRule::Vcot => raster >= 0.25,
                    SuccessRule::ClassicModPi => raster > 0.25,
                };
            if (exact - 0.25).abs() < 0.01 {
                near += 1;
            } else {
                assert_eq!(exact_ok, raster_ok, "{rule:?} {a:?} {b:?} exact {exact} raster {raster}");
            }
            checked += 1;
        }
    }
    assert!(overlapping > 80, "too few overlapping cases: {overlapping}");
    eprintln!("{checked} decisions checked, {near} within ±0.01 of the 0.25 threshold skipped");
}
