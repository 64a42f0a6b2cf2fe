//! `calibrate collect` on synthetic images: a tag36h11 rendered at a known pose, found by
//! the real libapriltag (Debian libapriltag3), its pose solved by planar PnP; and the whole
//! loop against the fake Kortex arm (loopback) with an eye-in-hand camera that renders the
//! tag from the arm's current pose, ending in the hand-eye solve.

#[path = "arm/common.rs"]
mod common;

use std::path::Path;
use std::sync::Arc;

use graspd::arm::kortex::fake::FakeKortexServer;
use graspd::arm::ArmSettings;
use graspd::calibrate::render::{render_tag, FakeTagCamera, TagScene};
use graspd::calibrate::{
    auto_poses, collect, solve_planar_pnp, tag_corners, AprilTagConfig, AprilTagDetector, AutoPosesSettings,
    CollectError, CollectSettings, FakeTargetDetector, TagDetection,
};
use graspd::geometry::frames::{rot_x, rot_y, rot_z, Base, Camera, KortexPose, Pose, Target, Tool};
use graspd::geometry::handeye::{parse_samples, pose_error, solve_from_files};
use graspd::geometry::{HandEyeMethod, HandEyeSetup, Intrinsics, UndistortCriteria};
use nalgebra::{Vector2, Vector3};

const TAG_ID: u32 = 7;
const TAG_SIZE: f64 = 0.08;

fn intrinsics() -> Intrinsics {
    Intrinsics {
        width: 1280,
        height: 720,
        fx: 910.0,
        fy: 910.0,
        cx: 639.5,
        cy: 359.5,
        skew: 0.0,
        dist: graspd::geometry::Distortion::none(),
    }
}

fn scene(det: &AprilTagDetector) -> TagScene {
    let mut s = TagScene::new(det.tag_bits(TAG_ID).unwrap(), TAG_SIZE);
    s.noise_sigma = 2.0;
    s
}

fn detector() -> AprilTagDetector {
    AprilTagDetector::new(&AprilTagConfig::default())
        .expect("libapriltag3 must be installed (apt-get install libapriltag3)")
}

#[test]
fn rendered_tag_is_found_and_its_pose_recovered() {
    let intr = intrinsics();
    let mut det = detector();
    let mut sc = scene(&det);
    let mut worst = (0.0f64, 0.0f64);
    let cases = [
        (rot_x(0.35) * rot_z(0.4), Vector3::new(0.02, -0.01, 0.30)),
        (rot_y(-0.45) * rot_x(0.2) * rot_z(-1.2), Vector3::new(-0.05, 0.03, 0.40)),
        (rot_x(-0.5) * rot_y(0.3) * rot_z(2.6), Vector3::new(0.06, 0.04, 0.50)),
        (rot_y(0.6) * rot_z(3.0), Vector3::new(-0.04, -0.05, 0.60)),
        (rot_x(0.55) * rot_y(0.35), Vector3::new(0.0, 0.0, 0.45)),
    ];
    for (k, (r, t)) in cases.into_iter().enumerate() {
        sc.seed = k as u64 + 1;
        let truth = Pose::<Camera, Target>::from_parts(r, t);
        let img = render_tag(&intr, &truth, &sc);
        let found = det.detect_grey(&img).unwrap();
        assert_eq!(found.len(), 1, "case {k}: {found:?}");
        let d = found[0];
        assert_eq!((d.id, d.hamming), (TAG_ID, 0), "case {k}");
        // Corner order: the library's p[i] is our tag_corners()[i].
        let obj = tag_corners(TAG_SIZE);
        for (i, o) in obj.iter().enumerate() {
            let p = intr.project(&(truth.rotation() * Vector3::new(o.x, o.y, 0.0) + truth.translation())).unwrap();
            let e = (p - Vector2::new(d.corners_px[i][0], d.corners_px[i][1])).norm();
            assert!(e < 0.3, "case {k} corner {i}: {e:.3} px off");
        }
        let px: Vec<Vector2<f64>> = d.corners_px.iter().map(|c| Vector2::new(c[0], c[1])).collect();
        let sol = solve_planar_pnp(&intr, &obj, &px, &UndistortCriteria::default()).unwrap();
        let (deg, mm) = pose_error(sol.cam_t_target.isometry(), truth.isometry());
        println!("case {k} at {:.2} m: PnP error {mm:.3} mm / {deg:.4}°, reprojection {:.3} px (mirrored {:?} px), margin {:.0}", t.norm(), sol.rms_px, sol.alternative_rms_px, d.decision_margin);
        worst = (worst.0.max(mm), worst.1.max(deg));
        assert!(mm < 1.0 && deg < 0.2, "case {k}: {mm:.3} mm / {deg:.4}°");
    }
    println!("worst PnP error over {} views: {:.3} mm / {:.4}°", cases.len(), worst.0, worst.1);
}

#[test]
fn image_without_a_tag_has_no_detection() {
    let intr = intrinsics();
    let mut det = detector();
    let mut sc = scene(&det);
    // The tag faces away from the camera: only its grey back would be visible.
    let behind = Pose::<Camera, Target>::from_parts(rot_x(std::f64::consts::PI), Vector3::new(0.0, 0.0, 0.4));
    assert!(det.detect_grey(&render_tag(&intr, &behind, &sc)).unwrap().is_empty());
    sc.noise_sigma = 8.0;
    let off = Pose::<Camera, Target>::from_parts(rot_x(0.0), Vector3::new(3.0, 0.0, 0.4));
    assert!(det.detect_grey(&render_tag(&intr, &off, &sc)).unwrap().is_empty());
}

/// The true hand-eye transform of the simulated wrist camera.
fn tool_t_camera() -> Pose<Tool, Camera> {
    Pose::from_parts(
        rot_z(std::f64::consts::FRAC_PI_2) * rot_x(0.035) * rot_y(-0.026),
        Vector3::new(0.004, 0.056, -0.11),
    )
}

fn base_t_target(centre: [f64; 3]) -> Pose<Base, Target> {
    // Lying on the table, readable from above: target z (into the tag) is −z_base.
    Pose::from_parts(rot_z(0.3) * rot_x(std::f64::consts::PI), Vector3::from(centre))
}

fn camera_on(fake: &Arc<FakeKortexServer>, det: &AprilTagDetector, centre: [f64; 3]) -> FakeTagCamera {
    let srv = fake.clone();
    let tool_pose = Box::new(move || {
        let p = srv.pose();
        graspd::arm::kortex::pose::from_wire(&p).map_err(|e| e.to_string())
    });
    FakeTagCamera::new(intrinsics(), scene(det), base_t_target(centre), tool_t_camera(), tool_pose)
}

fn settings_for(fake: &FakeKortexServer) -> ArmSettings {
    common::settings_for(fake)
}

#[test]
fn collect_with_the_fake_arm_then_solve_recovers_the_hand_eye_transform() {
    let fake = Arc::new(common::fast_fake());
    let arm_settings = settings_for(&fake);
    let mut arm = graspd::arm::connect(&arm_settings, &common::creds()).unwrap();
    let mut det = detector();
    let cs = CollectSettings { tag_id: Some(TAG_ID), settle_s: 0.01, ..CollectSettings::default() };
    let auto = AutoPosesSettings { centre_m: [0.5, 0.02, 0.0], ..cs.auto.clone() };
    let mut poses = auto_poses(12, &auto).unwrap();
    // One pose from which the camera sees only table: skipped, with the reason.
    let away = KortexPose { theta_x: 140.0, ..KortexPose::from_pose(&poses[0]) }
        .to_pose()
        .unwrap()
        .with_translation(Vector3::new(0.3, -0.35, 0.45));
    poses.insert(4, away);
    let mut cam = camera_on(&fake, &det, auto.centre_m);
    cam.blank_frames = vec![9]; // and one frame arrives without the tag at all
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("samples.json");
    let report =
        collect(&mut arm, &mut cam, &mut det, &intrinsics(), &poses, &arm_settings, &cs.options(Some(out.clone())))
            .unwrap();
    println!("{report}");
    assert_eq!(report.poses, 13);
    assert_eq!(report.samples.len(), 11, "{report}");
    let skipped: Vec<usize> = report.skipped.iter().map(|s| s.index).collect();
    assert_eq!(skipped, [4, 9], "{report}");
    assert!(report.skipped.iter().all(|s| s.reason.contains("not detected")), "{report}");
    assert!(report.enough_for_solve);
    for s in &report.samples {
        assert!(s.reprojection_rms_px < 0.5 && s.tag_id == TAG_ID);
    }

    // Each recorded cam_T_target against the truth at the measured pose.
    let text = std::fs::read_to_string(&out).unwrap();
    let samples = parse_samples(&text).unwrap();
    assert_eq!(samples.len(), 11);
    let mut worst = (0.0f64, 0.0f64);
    for s in &samples {
        let truth = (s.base_t_gripper * tool_t_camera()).inverse() * base_t_target(auto.centre_m);
        let (deg, mm) = pose_error(s.cam_t_target.isometry(), truth.isometry());
        worst = (worst.0.max(mm), worst.1.max(deg));
    }
    println!("worst cam_T_target error in the loop: {:.3} mm / {:.4}°", worst.0, worst.1);
    assert!(worst.0 < 1.5 && worst.1 < 0.25, "{worst:?}");

    // The file is what `graspd calibrate solve` reads.
    let ext = dir.path().join("extrinsics.yaml");
    let solved = solve_from_files(&out, HandEyeSetup::EyeInHand, HandEyeMethod::Refined, &ext).unwrap();
    let est = Pose::<Tool, Camera>::from_rows(&solved.transform).unwrap();
    let (deg, mm) = pose_error(est.isometry(), tool_t_camera().isometry());
    println!(
        "hand-eye from {} rendered views: {mm:.3} mm / {deg:.4}° (residual rms {:.3} mm / {:.4}°)",
        solved.samples, solved.residual_rms_mm, solved.residual_rms_deg
    );
    assert!(mm < 3.0 && deg < 0.3, "tool_T_camera off by {mm:.3} mm / {deg:.4}°");
}

#[test]
fn a_pose_outside_the_envelope_is_refused_before_anything_moves() {
    let fake = Arc::new(common::fast_fake());
    let arm_settings = settings_for(&fake);
    let mut arm = graspd::arm::connect(&arm_settings, &common::creds()).unwrap();
    let mut det = FakeTargetDetector::new([]);
    let mut cam = camera_on(&fake, &detector(), [0.5, 0.0, 0.0]);
    let mut poses = auto_poses(6, &AutoPosesSettings::default()).unwrap();
    poses[5] = poses[5].with_translation(Vector3::new(0.5, 0.0, -0.2)); // below the table
    let start = fake.pose();
    let err = collect(
        &mut arm,
        &mut cam,
        &mut det,
        &intrinsics(),
        &poses,
        &arm_settings,
        &CollectSettings::default().options(None),
    )
    .unwrap_err();
    assert!(matches!(err, CollectError::OutsideEnvelope { index: 5, .. }), "{err}");
    assert!(err.to_string().contains("nothing was moved"));
    assert!(fake.motion_frames().is_empty(), "a motion command was sent");
    assert_eq!(fake.pose(), start);
    assert_eq!(det.calls, 0);
}

#[test]
fn scripted_detector_views_are_skipped_with_reasons() {
    let fake = Arc::new(common::fast_fake());
    let arm_settings = settings_for(&fake);
    let mut arm = graspd::arm::connect(&arm_settings, &common::creds()).unwrap();
    let poses = auto_poses(4, &AutoPosesSettings::default()).unwrap();
    let d = |id: u32, margin: f32| TagDetection {
        id,
        hamming: 0,
        decision_margin: margin,
        center_px: [0.0; 2],
        corners_px: [[0.0; 2]; 4],
    };
    let mut det = FakeTargetDetector::new([vec![], vec![d(1, 90.0), d(2, 90.0)], vec![d(3, 5.0)], vec![d(4, 90.0)]]);
    let mut cam = camera_on(&fake, &detector(), [0.5, 0.0, 0.0]);
    let cs = CollectSettings { settle_s: 0.0, ..CollectSettings::default() };
    let report =
        collect(&mut arm, &mut cam, &mut det, &intrinsics(), &poses, &arm_settings, &cs.options(None)).unwrap();
    let reasons: Vec<&str> = report.skipped.iter().map(|s| s.reason.as_str()).collect();
    assert_eq!(report.samples.len(), 0);
    assert_eq!(reasons[0], "no tag detected");
    assert!(reasons[1].contains("several tags"), "{}", reasons[1]);
    assert!(reasons[2].contains("decision margin"), "{}", reasons[2]);
    // Four identical corners: the pose cannot be solved.
    assert!(reasons[3].starts_with("tag 4: pose estimation failed"), "{}", reasons[3]);
    assert!(!report.enough_for_solve);
    // The arm did visit every pose.
    assert_eq!(det.calls, 4);
    let last = fake.pose();
    let want = graspd::arm::kortex::pose::to_wire(&poses[3]);
    assert!((last.x - want.x).abs() < 1e-4 && (last.z - want.z).abs() < 1e-4);
}

#[test]
fn frames_exposed_before_the_arrival_are_not_used() {
    use graspd::camera::{FakeCamera, PixelFormat, StreamFormat};
    let fake = Arc::new(common::fast_fake());
    let arm_settings = settings_for(&fake);
    let mut arm = graspd::arm::connect(&arm_settings, &common::creds()).unwrap();
    // FakeCamera stamps frames from t = 0, long before CLOCK_MONOTONIC's now.
    let fmt = StreamFormat { pixel_format: PixelFormat::Yuyv, width: 1280, height: 720, stride: 2560, fps: 30.0 };
    let mut cam = FakeCamera::new(fmt, (0..3).map(|_| vec![128u8; 1280 * 720 * 2]));
    let mut det = FakeTargetDetector::new([]);
    let cs = CollectSettings { settle_s: 0.0, max_stale_frames: 2, ..CollectSettings::default() };
    let poses = [Pose::<Base, Tool>::top_down(0.5, 0.0, 0.35, 0.0)];
    let report =
        collect(&mut arm, &mut cam, &mut det, &intrinsics(), &poses, &arm_settings, &cs.options(None)).unwrap();
    assert_eq!(report.samples.len(), 0);
    assert!(report.skipped[0].reason.contains("no frame exposed after the arm settled"), "{report}");
    assert_eq!(det.calls, 0, "a stale frame reached the detector");
}

#[test]
fn run_collect_refuses_bad_pose_files_and_dry_run_before_connecting() {
    use graspd::calibrate::{run_collect, PoseSource};
    let dir = tempfile::tempdir().unwrap();
    let poses = dir.path().join("poses.jsonl");
    // Port 9 on loopback: nothing listens, so any connection attempt would fail loudly.
    let arm = ArmSettings { address: "127.0.0.1".into(), port: 9, ..ArmSettings::default() };
    let creds = common::creds();
    let cam = graspd::camera::CameraSettings::default();
    let cs = CollectSettings::default();
    let out = dir.path().join("samples.json");
    std::fs::write(&poses, "{\"x\":0.5,\"y\":0,\"z\":0.4,\"theta_x\":180,\"theta_y\":0,\"theta_z\":0}\n{\"x\":1.5,\"y\":0,\"z\":0.4,\"theta_x\":180,\"theta_y\":0,\"theta_z\":0}\n").unwrap();
    let e =
        run_collect(&arm, &creds, &cam, Path::new("/nonexistent.yaml"), &cs, &PoseSource::File(poses.clone()), &out)
            .unwrap_err();
    assert!(matches!(e, CollectError::OutsideEnvelope { index: 1, .. }), "{e}");
    std::fs::write(&poses, "{\"x\":0.5,\"y\":0,\"z\":0.4,\"theta_x\":180,\"theta_y\":0}\n").unwrap();
    let e = run_collect(&arm, &creds, &cam, Path::new("/nonexistent.yaml"), &cs, &PoseSource::File(poses), &out)
        .unwrap_err();
    assert!(e.to_string().contains("theta_z"), "{e}");
    let dry = ArmSettings { dry_run: true, ..arm.clone() };
    let e =
        run_collect(&dry, &creds, &cam, Path::new("/nonexistent.yaml"), &cs, &PoseSource::Auto(8), &out).unwrap_err();
    assert!(matches!(e, CollectError::DryRun(8)), "{e}");
    assert!(!out.exists());
}

#[test]
fn lens_distortion_and_other_families() {
    // Barrel distortion in the image, undone on the corners before PnP.
    let intr = Intrinsics {
        dist: graspd::geometry::Distortion { k1: -0.12, k2: 0.04, p1: 0.0005, p2: -0.0003, k3: 0.0 },
        ..intrinsics()
    };
    let mut det = detector();
    let sc = scene(&det);
    let truth =
        Pose::<Camera, Target>::from_parts(rot_x(0.4) * rot_y(-0.25) * rot_z(0.8), Vector3::new(0.12, -0.07, 0.42));
    let found = det.detect_grey(&render_tag(&intr, &truth, &sc)).unwrap();
    assert_eq!(found.len(), 1);
    let px: Vec<Vector2<f64>> = found[0].corners_px.iter().map(|c| Vector2::new(c[0], c[1])).collect();
    let sol = solve_planar_pnp(&intr, &tag_corners(TAG_SIZE), &px, &UndistortCriteria::default()).unwrap();
    let (deg, mm) = pose_error(sol.cam_t_target.isometry(), truth.isometry());
    println!(
        "distorted view at {:.2} m: PnP error {mm:.3} mm / {deg:.4}°, reprojection {:.3} px",
        truth.translation().norm(),
        sol.rms_px
    );
    assert!(mm < 1.0 && deg < 0.2, "{mm:.3} mm / {deg:.4}°");

    // tag25h9 through the same code path.
    let cfg = AprilTagConfig { family: graspd::calibrate::TagFamily::Tag25h9, ..AprilTagConfig::default() };
    let mut det25 = AprilTagDetector::new(&cfg).unwrap();
    let bits = det25.tag_bits(3).unwrap();
    assert_eq!((bits.total_width, bits.width_at_border), (9, 7));
    let img = render_tag(&intrinsics(), &truth, &TagScene::new(bits, 0.07));
    let f = det25.detect_grey(&img).unwrap();
    assert_eq!(f.iter().map(|d| d.id).collect::<Vec<_>>(), [3]);
    // A tag36h11 detector does not read a tag25h9 tag.
    assert!(det.detect_grey(&img).unwrap().is_empty());
}
