//! Pixel → pose end to end: a synthetic camera projects a known 3-D grasp into pixels with
//! the forward model, and pixel_to_pose must recover it.

use super::common;

use std::f64::consts::PI;

use common::{fixture, look_at, Rng};
use graspd::geometry::frames::{rot_x, rot_z, Base, Camera, KortexPose, Pose, Tool};
use graspd::geometry::grasp::{pixel_ray_to_plane, pixel_to_pose, pixel_to_pose_cli, PixelToPoseOptions};
use graspd::geometry::intrinsics::{Distortion, Intrinsics};
use graspd::geometry::working::{RoiSpec, WorkingImageMap};
use graspd::geometry::{Extrinsics, ExtrinsicsFile, Geometry, GeometryError, GeometrySettings, HandEyeSetup};
use graspd::grasp::GraspRect;
use nalgebra::{Point3, Vector2, Vector3};

fn d435(dist: Distortion) -> Intrinsics {
    Intrinsics { width: 1280, height: 720, fx: 912.35, fy: 911.27, cx: 641.82, cy: 363.44, skew: 0.0, dist }
}

fn mild() -> Distortion {
    Distortion { k1: 0.1283, k2: -0.2641, p1: 0.00071, p2: -0.00042, k3: 0.1017 }
}

fn strong() -> Distortion {
    Distortion { k1: -0.35, k2: 0.12, p1: 0.001, p2: 0.0005, k3: -0.02 }
}

/// A 3-D grasp on a horizontal plane.
struct Truth {
    centre: Vector3<f64>,
    yaw: f64,
    width: f64,
    finger: f64,
}

/// The pixel grasp the camera sees: the two opening end-points projected with the forward
/// (distorting) model, the rectangle centred between them; h from the jaw end-points.
fn observe(intr: &Intrinsics, base_t_cam: &Pose<Base, Camera>, t: &Truth) -> GraspRect {
    let cam_t_base = base_t_cam.inverse();
    let proj = |p: Vector3<f64>| -> Vector2<f64> {
        let pc = cam_t_base.isometry().transform_point(&Point3::from(p));
        intr.project(&pc.coords).expect("in front of the camera")
    };
    let u = Vector3::new(t.yaw.cos(), t.yaw.sin(), 0.0);
    let v = Vector3::new(-t.yaw.sin(), t.yaw.cos(), 0.0);
    let (ep, em) = (proj(t.centre + u * (t.width / 2.0)), proj(t.centre - u * (t.width / 2.0)));
    let (fp, fm) = (proj(t.centre + v * (t.finger / 2.0)), proj(t.centre - v * (t.finger / 2.0)));
    let mid = (ep + em) / 2.0;
    let a = ep - em;
    GraspRect { x: mid.x, y: mid.y, w: a.norm(), h: (fp - fm).norm(), theta_deg: a.y.atan2(a.x).to_degrees() }
}

/// Yaw difference modulo 180°, degrees.
fn yaw_err_deg(a: f64, b: f64) -> f64 {
    let d = (a - b).to_degrees().rem_euclid(180.0);
    d.min(180.0 - d)
}

fn check_recovery(
    intr: &Intrinsics,
    base_t_cam: &Pose<Base, Camera>,
    cur_yaw: f64,
    rng: &mut Rng,
    table_z: f64,
    label: &str,
) -> (f64, f64) {
    let opts = PixelToPoseOptions { table_z_m: table_z, ..Default::default() };
    let mut worst_pos: f64 = 0.0;
    let mut worst_w: f64 = 0.0;
    let mut checked = 0;
    while checked < 40 {
        let truth = Truth {
            centre: Vector3::new(rng.range(0.35, 0.65), rng.range(-0.15, 0.15), table_z),
            yaw: rng.range(-PI, PI),
            width: rng.range(0.02, 0.08),
            finger: rng.range(0.01, 0.03),
        };
        let g = observe(intr, base_t_cam, &truth);
        // Only grasps the camera sees: pixel_to_pose refuses a centre outside the image.
        if !(-0.5..=intr.width as f64 - 0.5).contains(&g.x) || !(-0.5..=intr.height as f64 - 0.5).contains(&g.y) {
            continue;
        }
        checked += 1;
        let r = pixel_to_pose(intr, base_t_cam, &g, &opts, cur_yaw).unwrap_or_else(|e| panic!("{label}: {e}"));
        // Width and yaw come from the two end-points, which the rectangle reproduces exactly.
        assert!((r.width_m - truth.width).abs() < 1e-7, "{label}: width {} vs {}", r.width_m, truth.width);
        assert!(
            yaw_err_deg(r.opening_yaw_rad, truth.yaw) < 1e-5,
            "{label}: yaw {} vs {}",
            r.opening_yaw_rad,
            truth.yaw
        );
        // The centre pixel is the midpoint of the projected ends, which under tilt and
        // distortion is not quite the projection of the 3-D midpoint (a perspective effect
        // of the ≤ 8 cm segment, ~1 mm at 40° tilt), and exactly 0 for a top-down pinhole.
        // The exact inverse is checked in pixel_to_pose_inverts_the_forward_model.
        let pos = (r.position.p.coords - truth.centre).norm();
        assert!(pos < 2e-3, "{label}: position error {} mm", pos * 1e3);
        // h is measured perpendicular in the image, which under tilt is not the projection
        // of the 3-D perpendicular: the jaw size is approximate by construction.
        assert!(
            (r.finger_m - truth.finger).abs() < 0.2 * truth.finger,
            "{label}: finger {} vs {}",
            r.finger_m,
            truth.finger
        );
        // Folding: the tool yaw is within 90° of the current wrist yaw.
        assert!(yaw_err_deg(r.tool_yaw_rad, truth.yaw) < 1e-5);
        let turn = (r.tool_yaw_rad - cur_yaw + PI).rem_euclid(2.0 * PI) - PI;
        assert!(turn.abs() <= PI / 2.0 + 1e-9, "{label}: wrist turn {}°", turn.to_degrees());
        worst_pos = worst_pos.max(pos);
        worst_w = worst_w.max((r.width_m - truth.width).abs());
    }
    (worst_pos, worst_w)
}

#[test]
fn centre_rays_are_exact_under_tilt_and_distortion() {
    // The ray through the projection of a 3-D point meets the plane at that point.
    let cam = look_at(Vector3::new(0.5, -0.45, 0.7), Vector3::new(0.5, 0.0, 0.0), Vector3::new(1.0, 0.0, 0.0));
    let opts = PixelToPoseOptions::default();
    let mut rng = Rng::new(7);
    for dist in [Distortion::none(), mild(), strong()] {
        let intr = d435(dist);
        for _ in 0..200 {
            let p = Vector3::new(rng.range(0.3, 0.7), rng.range(-0.2, 0.2), 0.0);
            let pc = cam.inverse().isometry().transform_point(&Point3::from(p));
            let px = intr.project(&pc.coords).unwrap();
            let q = pixel_ray_to_plane(&intr, &cam, px, 0.0, &opts).unwrap();
            assert!((q.p.coords - p).norm() < 1e-9, "{dist:?}: {} m", (q.p.coords - p).norm());
        }
    }
}

#[test]
fn eye_to_hand_recovers_grasps() {
    let mut rng = Rng::new(1);
    // Tilted fixed camera, ~40° off vertical, image x roughly along base x.
    let cam = look_at(Vector3::new(0.5, -0.55, 0.65), Vector3::new(0.5, 0.0, 0.0), Vector3::new(1.0, 0.0, 0.0));
    for (name, d) in [("pinhole", Distortion::none()), ("mild", mild()), ("strong", strong())] {
        let (pos, w) = check_recovery(&d435(d), &cam, 0.3, &mut rng, 0.0, name);
        eprintln!("eye-to-hand {name}: worst position {:.4} mm, width {:.2e} m", pos * 1e3, w);
    }
    // Straight down: perspective of a parallel plane is a similarity, so even the centre is exact.
    let down = look_at(Vector3::new(0.5, 0.0, 0.8), Vector3::new(0.5, 0.0, 0.0), Vector3::new(0.0, -1.0, 0.0));
    let (pos, _) = check_recovery(&d435(Distortion::none()), &down, 0.0, &mut rng, 0.02, "top-down");
    assert!(pos < 1e-9, "top-down pinhole position error {pos}");
}

#[test]
fn eye_in_hand_recovers_grasps_through_the_arm_pose() {
    let mut rng = Rng::new(2);
    // Wrist camera: 6 cm off the tool axis, looking along tool z, slightly toed-in.
    let tool_t_cam = Pose::<Tool, Camera>::from_parts(rot_x(-0.12) * rot_z(PI / 2.0), Vector3::new(0.0, 0.06, -0.03));
    for (k, d) in [Distortion::none(), mild()].into_iter().enumerate() {
        // The arm hovers above the workspace, tool pointing down with some yaw and tilt.
        let arm = KortexPose { x: 0.5, y: 0.0, z: 0.45, theta_x: 172.0, theta_y: 6.0, theta_z: 25.0 + 40.0 * k as f64 };
        let base_t_tool = arm.to_pose().unwrap();
        let cam = base_t_tool * tool_t_cam;
        let cur = graspd::geometry::grasp::tool_yaw(&base_t_tool);
        let (pos, _) = check_recovery(&d435(d), &cam, cur, &mut rng, -0.01, "eye-in-hand");
        eprintln!("eye-in-hand {k}: worst position {:.4} mm", pos * 1e3);
    }
}

#[test]
fn rays_nearly_parallel_to_the_table_are_refused() {
    // Camera 5 cm above the table looking almost horizontally.
    let cam = look_at(Vector3::new(0.0, 0.0, 0.05), Vector3::new(1.0, 0.0, 0.05), Vector3::new(0.0, -1.0, 0.0));
    let intr = d435(Distortion::none());
    let g = GraspRect { x: 641.82, y: 500.0, w: 30.0, h: 10.0, theta_deg: 0.0 };
    let e = pixel_to_pose(&intr, &cam, &g, &PixelToPoseOptions::default(), 0.0).unwrap_err();
    match e {
        GeometryError::RayNearlyParallel { elevation_deg, min_deg, .. } => {
            assert!(elevation_deg < min_deg && elevation_deg > 0.0)
        }
        other => panic!("{other}"),
    }
    // The same pixel is accepted when the threshold is lowered below its elevation (~8.5°).
    let opts = PixelToPoseOptions { min_ray_elevation_rad: 5f64.to_radians(), ..Default::default() };
    assert!(pixel_to_pose(&intr, &cam, &g, &opts, 0.0).is_ok());
    // Pixels above the horizon never reach the table.
    let up = GraspRect { y: 100.0, ..g };
    assert!(pixel_to_pose(&intr, &cam, &up, &opts, 0.0).is_err());
}

#[test]
fn intrinsics_fixtures_of_both_formats_agree() {
    let (ros, f1) = Intrinsics::load(&fixture("ros_camera_info_1280x720.yaml")).unwrap();
    let (cv, f2) = Intrinsics::load(&fixture("opencv_calib_1280x720.yaml")).unwrap();
    assert_ne!(f1, f2);
    assert_eq!(ros, cv);
    assert_eq!(ros, d435(mild()));
}

#[test]
fn size_mismatch_is_a_clear_error() {
    let settings = GeometrySettings {
        intrinsics_path: fixture("ros_camera_info_1280x720.yaml"),
        extrinsics_path: fixture("extrinsics_eye_to_hand_topdown.yaml"),
        mode: HandEyeSetup::EyeToHand,
        ..Default::default()
    };
    let e = Geometry::load(&settings, 640, 480).unwrap_err();
    assert!(matches!(
        e,
        GeometryError::SizeMismatch { file_width: 1280, file_height: 720, cam_width: 640, cam_height: 480 }
    ));
    let msg = e.to_string();
    assert!(msg.contains("1280×720") && msg.contains("640×480") && msg.contains("recalibrate"), "{msg}");
    assert!(Geometry::load(&settings, 1280, 720).is_ok());
    let wrong_mode = GeometrySettings { mode: HandEyeSetup::EyeInHand, ..settings };
    assert!(matches!(Geometry::load(&wrong_mode, 1280, 720), Err(GeometryError::ModeMismatch { .. })));
}

#[test]
fn cli_hand_computed_eye_to_hand() {
    // Pinhole f = 900, camera 1 m above z = 0 looking down; table at 0.1 → depth 0.9 m.
    // Pixel (730, 360) is 90 px right of centre: camera x = 0.09 m → base y = −0.09.
    // θ = 30°: image (cos30, sin30) → base (−sin30, −cos30), yaw −120° ≡ 60°.
    let r = pixel_to_pose_cli(
        &fixture("opencv_pinhole_1280x720.yaml"),
        &fixture("extrinsics_eye_to_hand_topdown.yaml"),
        0.1,
        None,
        (730.0, 360.0, 90.0, 45.0, 30.0),
    )
    .unwrap();
    let want = [0.5, -0.09, 0.1];
    for (a, b) in r.position_base_m.iter().zip(want) {
        assert!((a - b).abs() < 1e-12, "{:?}", r.position_base_m);
    }
    assert!((r.yaw_deg - 60.0).abs() < 1e-9, "{}", r.yaw_deg);
    assert!((r.width_m - 0.09).abs() < 1e-12);
    let k = r.kortex_pose;
    assert!((k.theta_x - 180.0).abs() < 1e-9 && k.theta_y.abs() < 1e-9 && (k.theta_z - 60.0).abs() < 1e-9, "{k:?}");
    // The JSON has exactly the documented shape.
    let text = serde_json::to_string(&r).unwrap();
    eprintln!("{text}");
    assert!(text.starts_with("{\"position_base_m\":["), "{text}");
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let mut keys: Vec<_> = v.as_object().unwrap().keys().cloned().collect();
    keys.sort();
    assert_eq!(keys, ["kortex_pose", "position_base_m", "width_m", "yaw_deg"]);
    let mut kk: Vec<_> = v["kortex_pose"].as_object().unwrap().keys().cloned().collect();
    kk.sort();
    assert_eq!(kk, ["theta_x", "theta_y", "theta_z", "x", "y", "z"]);
    // With the wrist at 170°, the equivalent yaw −120° is nearer... 60° is 110° away, −120° is 70° away.
    let arm = KortexPose { x: 0.4, y: 0.0, z: 0.4, theta_x: 180.0, theta_y: 0.0, theta_z: 170.0 };
    let r2 = pixel_to_pose_cli(
        &fixture("opencv_pinhole_1280x720.yaml"),
        &fixture("extrinsics_eye_to_hand_topdown.yaml"),
        0.1,
        Some(arm),
        (730.0, 360.0, 90.0, 45.0, 30.0),
    )
    .unwrap();
    assert!((r2.yaw_deg + 120.0).abs() < 1e-9, "{}", r2.yaw_deg);
}

#[test]
fn cli_eye_in_hand_needs_and_uses_the_arm_pose() {
    let intr = fixture("opencv_pinhole_1280x720.yaml");
    let ext = fixture("extrinsics_eye_in_hand.yaml");
    let e = pixel_to_pose_cli(&intr, &ext, 0.0, None, (640.0, 360.0, 90.0, 45.0, 0.0)).unwrap_err();
    assert!(matches!(e, GeometryError::MissingArmPose));
    // Tool straight down at (0.4, 0.1, 0.5), yaw 0: tool x = base x, tool y = −base y, tool z = −base z.
    // The camera sits at tool (0, 0.06, −0.03) → base (0.4, 0.04, 0.53), looking down; the
    // principal ray hits z = 0 at (0.4, 0.04, 0); 90 px at depth 0.53 m with f = 900 is 0.053 m.
    let arm = KortexPose { x: 0.4, y: 0.1, z: 0.5, theta_x: 180.0, theta_y: 0.0, theta_z: 0.0 };
    let r = pixel_to_pose_cli(&intr, &ext, 0.0, Some(arm), (640.0, 360.0, 90.0, 45.0, 0.0)).unwrap();
    let want = [0.4, 0.04, 0.0];
    for (a, b) in r.position_base_m.iter().zip(want) {
        assert!((a - b).abs() < 1e-12, "{:?}", r.position_base_m);
    }
    assert!((r.width_m - 0.053).abs() < 1e-12, "{}", r.width_m);
    assert!(r.yaw_deg.abs() < 1e-9);
}

/// Issue 15 item 12: `graspd pixel-to-pose` (the CLI function) and the daemon's path
/// (`Geometry::grasp_from_working`) refuse a grasp outside the camera image.
#[test]
fn grasps_outside_the_image_are_refused_on_both_paths() {
    let e = pixel_to_pose_cli(
        &fixture("opencv_pinhole_1280x720.yaml"),
        &fixture("extrinsics_eye_to_hand_topdown.yaml"),
        0.1,
        None,
        (-100.0, 360.0, 90.0, 45.0, 30.0),
    )
    .unwrap_err();
    assert!(matches!(e, GeometryError::GraspOutsideImage { .. }), "{e}");
    let settings = GeometrySettings { mode: HandEyeSetup::EyeToHand, ..Default::default() };
    let geo = Geometry::load_from(
        &settings,
        &fixture("opencv_pinhole_1280x720.yaml"),
        &fixture("extrinsics_eye_to_hand_topdown.yaml"),
        1280,
        720,
    )
    .unwrap();
    // Top-left ROI: the working image is the left 720×720 square; x = 500 of 416 is past
    // the right edge of the square but inside the frame, x = 1000 maps past the frame's edge.
    let inside = GraspRect { x: 500.0, y: 200.0, w: 40.0, h: 10.0, theta_deg: 0.0 };
    geo.grasp_from_working(&inside, None, None).unwrap();
    let outside = GraspRect { x: 1000.0, y: 200.0, w: 40.0, h: 10.0, theta_deg: 0.0 };
    let e = geo.grasp_from_working(&outside, None, None).unwrap_err();
    assert!(matches!(e, GeometryError::GraspOutsideImage { width: 1280, height: 720, .. }), "{e}");
    let below = GraspRect { x: 100.0, y: -30.0, w: 40.0, h: 10.0, theta_deg: 0.0 };
    assert!(matches!(geo.grasp_from_working(&below, None, None), Err(GeometryError::GraspOutsideImage { .. })));
}

#[test]
fn working_image_grasps_map_back_through_the_roi() {
    let intr = d435(mild());
    let cam = look_at(Vector3::new(0.5, -0.45, 0.7), Vector3::new(0.5, 0.0, 0.0), Vector3::new(1.0, 0.0, 0.0));
    let dir = tempfile::tempdir().unwrap();
    let ext_path = dir.path().join("ext.yaml");
    ExtrinsicsFile::new(&Extrinsics::EyeToHand { base_t_camera: cam }).save(&ext_path).unwrap();
    for roi in [RoiSpec::TopLeft, RoiSpec::Centred, RoiSpec::Explicit { x: 200, y: 20, side: 640 }] {
        let settings = GeometrySettings { mode: HandEyeSetup::EyeToHand, roi, ..Default::default() };
        let geo =
            Geometry::load_from(&settings, &fixture("ros_camera_info_1280x720.yaml"), &ext_path, 1280, 720).unwrap();
        let truth = Truth { centre: Vector3::new(0.45, -0.02, 0.0), yaw: 0.4, width: 0.05, finger: 0.02 };
        let g_cam = observe(&intr, &cam, &truth);
        let map = WorkingImageMap::new(roi, 1280, 720, 416).unwrap();
        let g_work = map.grasp_to_working(&g_cam);
        let r = geo.grasp_from_working(&g_work, None, None).unwrap();
        assert!((r.width_m - truth.width).abs() < 1e-7 && yaw_err_deg(r.opening_yaw_rad, truth.yaw) < 1e-5, "{roi:?}");
        assert!((r.position.p.coords - truth.centre).norm() < 5e-4, "{roi:?}");
    }
}

/// The base-frame point on the plane z = `z` that the forward model images at `px`, found
/// by Newton iterations on `Intrinsics::project` alone (independent of the undistortion
/// code under test).
fn seen_at(
    intr: &Intrinsics,
    base_t_cam: &Pose<Base, Camera>,
    px: Vector2<f64>,
    z: f64,
    start: Vector3<f64>,
) -> Vector3<f64> {
    let cam_t_base = base_t_cam.inverse();
    let f = |xy: Vector2<f64>| -> Vector2<f64> {
        let pc = cam_t_base.isometry().transform_point(&Point3::new(xy.x, xy.y, z));
        intr.project(&pc.coords).unwrap() - px
    };
    let mut xy = Vector2::new(start.x, start.y);
    for _ in 0..50 {
        let r = f(xy);
        let h = 1e-7;
        let jx = (f(xy + Vector2::new(h, 0.0)) - r) / h;
        let jy = (f(xy + Vector2::new(0.0, h)) - r) / h;
        let j = nalgebra::Matrix2::from_columns(&[jx, jy]);
        xy -= j.try_inverse().unwrap() * r;
        if r.norm() < 1e-11 {
            break;
        }
    }
    assert!(f(xy).norm() < 1e-9);
    Vector3::new(xy.x, xy.y, z)
}

#[test]
fn pixel_to_pose_inverts_the_forward_model() {
    // Grasps given as pixel rectangles; the 3-D truth is what the forward model images at
    // the rectangle's centre and end-points. Recovery must be exact (≪ 1 µm) for tilted
    // cameras, with and without distortion, eye-to-hand and eye-in-hand.
    let mut rng = Rng::new(3);
    let tilted = look_at(Vector3::new(0.5, -0.55, 0.65), Vector3::new(0.5, 0.0, 0.0), Vector3::new(1.0, 0.0, 0.0));
    let tool_t_cam = Pose::<Tool, Camera>::from_parts(rot_x(-0.12) * rot_z(PI / 2.0), Vector3::new(0.0, 0.06, -0.03));
    let arm = KortexPose { x: 0.5, y: 0.0, z: 0.45, theta_x: 172.0, theta_y: 6.0, theta_z: 25.0 }.to_pose().unwrap();
    let wrist = arm * tool_t_cam;
    let z = 0.015;
    let opts = PixelToPoseOptions { table_z_m: z, ..Default::default() };
    for (label, cam) in [("eye-to-hand", tilted), ("eye-in-hand", wrist)] {
        for dist in [Distortion::none(), mild(), strong()] {
            let intr = d435(dist);
            let mut worst: f64 = 0.0;
            for _ in 0..30 {
                let g = GraspRect {
                    x: rng.range(300.0, 980.0),
                    y: rng.range(150.0, 570.0),
                    w: rng.range(30.0, 150.0),
                    h: rng.range(10.0, 40.0),
                    theta_deg: rng.range(0.0, 180.0),
                };
                let th = g.theta_deg.to_radians();
                let c = Vector2::new(g.x, g.y);
                let along = Vector2::new(th.cos(), th.sin()) * (g.w / 2.0);
                let across = Vector2::new(-th.sin(), th.cos()) * (g.h / 2.0);
                let guess = Vector3::new(0.5, 0.0, z);
                let centre = seen_at(&intr, &cam, c, z, guess);
                let (ep, em) = (seen_at(&intr, &cam, c + along, z, centre), seen_at(&intr, &cam, c - along, z, centre));
                let (fp, fm) =
                    (seen_at(&intr, &cam, c + across, z, centre), seen_at(&intr, &cam, c - across, z, centre));
                let r = pixel_to_pose(&intr, &cam, &g, &opts, 0.0).unwrap();
                let a = ep - em;
                let err = [
                    (r.position.p.coords - centre).norm(),
                    (r.width_m - a.norm()).abs(),
                    (r.finger_m - (fp - fm).norm()).abs(),
                ];
                for e in err {
                    assert!(e < 1e-7, "{label} {dist:?}: {err:?}");
                }
                assert!(yaw_err_deg(r.opening_yaw_rad, a.y.atan2(a.x)) < 1e-6);
                worst = worst.max(err[0]);
            }
            eprintln!("{label} {dist:?}: worst position error {:.2e} m", worst);
        }
    }
}
