//! The lift check through the daemon's two threads, against the fake Kortex arm: the arm
//! thread stops the lift 5 cm up and asks the inference thread (which owns the camera and the
//! model, and is waiting on this very grasp) for a second look. A look that finds the named
//! object where the held one must be lets the lift go on; one that finds it elsewhere puts
//! the object back on its spot before the lift, and the command ends `missed`. And the same
//! eye-to-hand cell's first look: a frame taken while the gripper is over the working image is
//! refused before the model runs, and the arm stays still.

use super::common;

use std::f64::consts::PI;
use std::time::Duration;

use graspd::arm::kortex::fake::{FakeArmConfig, FakeKortexServer};
use graspd::camera::{CameraError, Frame, FrameSource, FrameStats, StreamFormat};
use graspd::daemon::pipeline::{CapturePose, Perception};
use graspd::daemon::service::Pipeline;
use graspd::geometry::frames::rot_x;
use graspd::geometry::intrinsics::Intrinsics;
use graspd::geometry::working::WorkingImageMap;
use graspd::geometry::{Extrinsics, Geometry, Pose};
use graspd::model::{FakeModel, PixelBox};

use common::{answer, client, config, grasp};

/// Grey frames, each exposed when it is asked for (a live camera's newest frame).
struct FreshFrames {
    frame: Frame,
    n: u64,
}

impl FrameSource for FreshFrames {
    fn latest(&mut self, _: Duration) -> Result<&Frame, CameraError> {
        self.n += 1;
        self.frame =
            Frame::rendered(image::RgbImage::from_pixel(640, 480, image::Rgb([128, 128, 128])), self.n as u32, self.n);
        Ok(&self.frame)
    }
    fn stats(&self) -> FrameStats {
        FrameStats::default()
    }
    fn format(&self) -> StreamFormat {
        StreamFormat::rgb(640, 480, 30.0)
    }
    fn describe(&self) -> String {
        "fresh grey frames".into()
    }
}

/// An eye-to-hand cell: the shipped intrinsics, the camera 0.8 m above (0.45, 0) looking
/// straight down; the model answers the grasp at the working image's centre and then `second`.
fn perception(cfg: &graspd::config::Config, second: PixelBox, capture: CapturePose) -> Perception {
    let fc = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("firmware_config");
    let (intrinsics, _) = Intrinsics::load(&fc.join("intrinsics.yaml")).unwrap();
    let base_t_camera = Pose::from_parts(rot_x(PI), nalgebra::Vector3::new(0.45, 0.0, 0.8));
    let mut look = answer(208.0, 208.0, 40.0).unwrap();
    look.bbox = second;
    Perception {
        camera: Box::new(FreshFrames { frame: Frame::empty(), n: 0 }),
        model: Box::new(FakeModel::new(vec![answer(208.0, 208.0, 40.0), Ok(look)])),
        geometry: Geometry {
            intrinsics,
            extrinsics: Extrinsics::EyeToHand { base_t_camera },
            working: WorkingImageMap::new(cfg.geometry.roi, 640, 480, cfg.geometry.working_size).unwrap(),
            options: cfg.geometry.options(),
        },
        capture,
        frame_timeout: Duration::from_secs(1),
        grasp_box_margin: cfg.model.grasp_box_margin,
        kind_check: None,
    }
}

/// One "cup" command in the cell above against the fake arm, which waits at `home` (its
/// default Home when `None`); `watched`: the arm's pose is read with the frame.
fn command(
    second: PixelBox,
    arm: graspd::arm::ArmSettings,
    home: Option<graspd::arm::kortex::proto::base::Pose>,
    watched: bool,
) -> serde_json::Value {
    let cfg = config();
    let mut fake = FakeArmConfig { time_scale: 0.02, gripper_object_at: Some(common::OBJECT_AT), ..Default::default() };
    if let Some(home) = home {
        fake.home_pose = home;
    }
    let server = FakeKortexServer::start_local(fake).unwrap();
    let capture =
        if watched { CapturePose::Watched(std::sync::Arc::new(client(&cfg, &server))) } else { CapturePose::NotNeeded };
    let p = Pipeline::start(
        perception(&cfg, second, capture),
        Box::new(client(&cfg, &server)),
        arm,
        None,
        Default::default(),
        None,
    )
    .unwrap();
    let r = grasp(&p.handle, "cup", true);
    p.shutdown();
    r.fields["result"].clone()
}

fn run(second: PixelBox) -> (serde_json::Value, Vec<f64>, f64) {
    let mut arm = config().arm;
    arm.lift_check_m = 0.05;
    let rec = command(second, arm, None, false);
    let zs: Vec<f64> = rec["motions"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|m| m["kind"] == "move_to")
        .map(|m| m["target"]["z_m"].as_f64().unwrap())
        .collect();
    let grasp_z = rec["pose"]["position_base_m"][2].as_f64().unwrap();
    (rec, zs, grasp_z)
}

#[test]
fn a_second_look_where_the_held_object_must_be_lets_the_lift_go_on() {
    let (rec, zs, z) = run(PixelBox { x1: 150, y1: 150, x2: 260, y2: 260 });
    assert_eq!(rec["outcome"], "succeeded", "{rec}");
    assert_eq!(rec["lift_check"]["held"], true, "{rec}");
    assert!(rec["lift_check"]["iou"].as_f64().unwrap() > 0.8, "the lift moves a point under the camera little: {rec}");
    // Pre-grasp, descend, up 5 cm to look, on up to the lift height.
    let want = [z + 0.10, z, z + 0.05, z + 0.15];
    assert_eq!(zs.len(), 4, "{zs:?}");
    assert!(zs.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-9), "{zs:?} against {want:?}");
}

#[test]
fn a_second_look_that_finds_the_named_object_elsewhere_puts_the_held_one_back() {
    let (rec, zs, z) = run(PixelBox { x1: 300, y1: 20, x2: 400, y2: 120 });
    assert_eq!(rec["outcome"], "missed", "{rec}");
    let reason = rec["reason"].as_str().unwrap();
    assert!(reason.contains("lift check") && reason.contains("another object was taken"), "{reason}");
    assert_eq!(rec["lift_check"]["held"], false, "{rec}");
    // Up 5 cm to look, then down onto the spot it came from and back off: never the lift.
    let want = [z + 0.10, z, z + 0.05, z, z + 0.10];
    assert_eq!(zs.len(), 5, "{zs:?}");
    assert!(zs.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-9), "{zs:?} against {want:?}");
    // The release: open, close, then open again on the table before Home.
    let grippers: Vec<f64> = rec["motions"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|m| m["kind"] == "gripper")
        .map(|m| m["closed_fraction"].as_f64().unwrap())
        .collect();
    assert_eq!(grippers.len(), 3, "{rec}");
    assert!(grippers[2] < 1.0 && grippers[2] == grippers[0], "{grippers:?}");
    assert_eq!(rec["motions"].as_array().unwrap().last().unwrap()["kind"], "home", "{rec}");
}

/// The cell above with the arm's pose watched at capture, the fake arm waiting at `home`
/// (metres, degrees).
fn run_watched(home: [f32; 6]) -> serde_json::Value {
    let [x, y, z, theta_x, theta_y, theta_z] = home;
    let home = graspd::arm::kortex::proto::base::Pose { x, y, z, theta_x, theta_y, theta_z };
    command(PixelBox { x1: 150, y1: 150, x2: 260, y2: 260 }, config().arm, Some(home), true)
}

#[test]
fn a_frame_with_the_gripper_over_the_table_is_refused_and_the_arm_stays_still() {
    // Kinova's Home, 43 cm up over (0.46, 0): straight under the camera.
    let rec = run_watched([0.457, 0.0013, 0.434, 90.0, 0.0, 90.0]);
    assert_eq!(rec["outcome"], "refused", "{rec}");
    assert_eq!(rec["stage"], "camera", "{rec}");
    assert!(rec["reason"].as_str().unwrap().contains("the arm is in the camera's view"), "{rec}");
    assert!(rec["bbox"].is_null(), "the model never ran: {rec}");
    assert!(rec["motions"].as_array().is_none_or(|m| m.is_empty()), "{rec}");
    // Parked aside, out of the view: the same command grasps.
    let rec = run_watched([0.1, -0.45, 0.45, 180.0, 0.0, 90.0]);
    assert_eq!(rec["outcome"], "succeeded", "{rec}");
}
