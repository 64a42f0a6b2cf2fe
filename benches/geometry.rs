//! Geometry and metric micro-benchmarks (harness = false): prints ns/op and ratios.
//!
//! `cargo bench --no-default-features --bench geometry`

use std::hint::black_box;
use std::time::Instant;

use graspd::eval::metric::iou;
use graspd::geometry::frames::{rot_x, rot_z, Base, Camera, Pose, Target, Tool};
use graspd::geometry::grasp::{pixel_to_pose, PixelToPoseOptions};
use graspd::geometry::handeye::{solve_hand_eye, HandEyeMethod, HandEyeSample};
use graspd::geometry::intrinsics::{Distortion, Intrinsics, UndistortCriteria};
use graspd::geometry::HandEyeSetup;
use graspd::grasp::GraspRect;
use nalgebra::{Vector2, Vector3};

/// Runs `f` for about `budget_ms`, returns ns per call (best of 5 rounds).
fn time_ns<F: FnMut()>(budget_ms: u64, mut f: F) -> f64 {
    // Calibrate the batch size.
    let mut n = 1u64;
    loop {
        let t = Instant::now();
        for _ in 0..n {
            f();
        }
        if t.elapsed().as_millis() as u64 >= budget_ms / 10 || n > 1 << 30 {
            break;
        }
        n *= 2;
    }
    (0..5)
        .map(|_| {
            let t = Instant::now();
            for _ in 0..n {
                f();
            }
            t.elapsed().as_nanos() as f64 / n as f64
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    let pinhole = Intrinsics {
        width: 1280,
        height: 720,
        fx: 912.35,
        fy: 911.27,
        cx: 641.82,
        cy: 363.44,
        skew: 0.0,
        dist: Distortion::none(),
    };
    let distorted = Intrinsics {
        dist: Distortion { k1: 0.1283, k2: -0.2641, p1: 0.00071, p2: -0.00042, k3: 0.1017 },
        ..pinhole.clone()
    };
    let strong =
        Intrinsics { dist: Distortion { k1: -0.35, k2: 0.12, p1: 0.001, p2: 0.0005, k3: -0.02 }, ..pinhole.clone() };
    let cam =
        Pose::<Base, Camera>::from_parts(rot_z(0.1) * rot_x(std::f64::consts::PI - 0.6), Vector3::new(0.5, -0.45, 0.7));
    let g = GraspRect { x: 900.0, y: 500.0, w: 80.0, h: 25.0, theta_deg: 35.0 };
    let opts = PixelToPoseOptions::default();
    pixel_to_pose(&pinhole, &cam, &g, &opts, 0.0).expect("bench grasp must be valid");

    println!("geometry bench (release, one core)");
    let crit = UndistortCriteria::default();
    let px = Vector2::new(1100.0, 650.0);
    let u0 = time_ns(300, || {
        black_box(pinhole.undistort(black_box(px), &crit).unwrap());
    });
    let u1 = time_ns(300, || {
        black_box(distorted.undistort(black_box(px), &crit).unwrap());
    });
    let u2 = time_ns(300, || {
        black_box(strong.undistort(black_box(px), &crit).unwrap());
    });
    println!("undistort one pixel:   no distortion {u0:8.1} ns/op | mild {u1:8.1} ns/op ({:.1}x) | strong k1=-0.35 {u2:8.1} ns/op ({:.1}x)", u1 / u0, u2 / u0);

    let p0 = time_ns(300, || {
        black_box(pixel_to_pose(&pinhole, &cam, black_box(&g), &opts, 0.0).unwrap());
    });
    let p1 = time_ns(300, || {
        black_box(pixel_to_pose(&distorted, &cam, black_box(&g), &opts, 0.0).unwrap());
    });
    let p2 = time_ns(300, || {
        black_box(pixel_to_pose(&strong, &cam, black_box(&g), &opts, 0.0).unwrap());
    });
    println!("pixel_to_pose (5 rays): no distortion {p0:8.1} ns/op | mild {p1:8.1} ns/op ({:.2}x) | strong {p2:8.1} ns/op ({:.2}x)", p1 / p0, p2 / p0);

    let a = GraspRect::new(200.0, 210.0, 80.0, 30.0, 20.0);
    let b = GraspRect::new(210.0, 205.0, 70.0, 35.0, 45.0);
    let far = GraspRect::new(20.0, 20.0, 10.0, 10.0, 0.0);
    let i1 = time_ns(300, || {
        black_box(iou(black_box(&a), black_box(&b)));
    });
    let i0 = time_ns(300, || {
        black_box(iou(black_box(&a), black_box(&far)));
    });
    println!("rectangle IoU (exact):  overlapping {i1:8.1} ns/op | disjoint {i0:8.1} ns/op");

    // Hand-eye solve times on a synthetic eye-in-hand set.
    for n in [10usize, 20] {
        let x = Pose::<Tool, Camera>::from_parts(rot_z(1.5) * rot_x(0.1), Vector3::new(0.01, 0.06, -0.03));
        let base_t_target = Pose::<Base, Target>::from_parts(rot_z(0.3), Vector3::new(0.55, 0.05, 0.0));
        let samples: Vec<HandEyeSample> = (0..n)
            .map(|k| {
                let a = k as f64;
                let r = rot_z(0.7 * a)
                    * rot_x(0.5 * (1.3 * a).sin())
                    * nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), 0.5 * (0.7 * a).cos())
                    * rot_x(std::f64::consts::PI);
                let base_t_cam =
                    Pose::<Base, Camera>::from_parts(r, Vector3::new(0.6 + 0.05 * a.sin(), 0.05 * a.cos(), 0.4));
                HandEyeSample {
                    base_t_gripper: base_t_cam * x.inverse(),
                    cam_t_target: base_t_cam.inverse() * base_t_target,
                }
            })
            .collect();
        let mut line = format!("hand-eye solve, {n:2} samples:");
        for m in HandEyeMethod::ALL {
            let t = time_ns(500, || {
                black_box(solve_hand_eye(black_box(&samples), HandEyeSetup::EyeInHand, m).unwrap());
            });
            line.push_str(&format!(" {} {:.3} ms |", m.name(), t / 1e6));
        }
        println!("{}", line.trim_end_matches('|'));
    }
}
