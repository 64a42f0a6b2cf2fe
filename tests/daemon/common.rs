//! Shared by the daemon tests: the shipped cell's config, a scripted model, the
//! perception stage around recorded frames, a Kortex client to a fake arm.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::time::Duration;

use graspd::arm::kortex::fake::FakeKortexServer;
use graspd::arm::KortexClient;
use graspd::camera::RecordedSource;
use graspd::command::BusyPolicy;
use graspd::command::{Command, CommandHandler, Origin, Request, Response};
use graspd::config::Config;
use graspd::daemon::pipeline::{CapturePose, Perception};
use graspd::daemon::service::Pipeline;
use graspd::geometry::Geometry;
use graspd::grasp::GraspRect;
use graspd::model::{CropRegion, FakeModel, ModelError, PixelBox, QueryOutput, QueryTimings};

/// The firmware config. The fake arms of these tests stop the fingers at a fixed
/// position (an object of some width), so any opening short of fully closed is a hit.
pub fn config() -> Config {
    let mut cfg = Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("firmware_config/graspd.toml")).unwrap();
    cfg.arm.missed_grasp_tolerance_m = 0.085;
    cfg
}

/// Where the test fakes' fingers stop when closing (an object ~34 mm wide).
pub const OBJECT_AT: f32 = 0.6;

/// A model answer: a grasp at working pixel (x, y), opening w.
pub fn answer(x: f64, y: f64, w: f64) -> Result<QueryOutput, ModelError> {
    Ok(QueryOutput {
        object: "cup".into(),
        detect_ids: vec![],
        bbox: PixelBox { x1: 150, y1: 150, x2: 260, y2: 260 },
        crop: CropRegion { left: 135, top: 135, right: 275, bottom: 275 },
        actions: vec![],
        grasp_ids: vec![],
        grasp: GraspRect { x, y, w, h: 20.0, theta_deg: 30.0 },
        timings: QueryTimings::default(),
    })
}

/// Recorded frames, the scripted model, the cell's geometry, the dry-run capture pose.
pub fn perception(cfg: &Config, outputs: Vec<Result<QueryOutput, ModelError>>) -> Perception {
    Perception {
        camera: Box::new(RecordedSource::open(&cfg.dry_run.frames, true).unwrap()),
        model: Box::new(FakeModel::new(outputs)),
        geometry: Geometry::load(&cfg.geometry, 640, 480).unwrap(),
        capture: CapturePose::Fixed(cfg.dry_run.capture_pose.unwrap().to_pose().unwrap()),
        frame_timeout: Duration::from_secs(1),
        grasp_box_margin: cfg.model.grasp_box_margin,
        kind_check: None,
    }
}

/// A session with the fake arm, using the cell's arm settings on loopback.
pub fn client(cfg: &Config, server: &FakeKortexServer) -> KortexClient {
    let mut arm = cfg.arm.clone();
    arm.address = "127.0.0.1".into();
    arm.port = server.addr().port();
    graspd::arm::connect(&arm, &arm.credentials("admin".into())).unwrap()
}

/// A command as the button path would send it.
pub fn request(h: &dyn CommandHandler, command: Command, wait: bool) -> Response {
    h.handle(Request { command, wait, origin: Origin::Button, utterance: None, corrected_from: None })
}

pub fn grasp(h: &dyn CommandHandler, object: &str, wait: bool) -> Response {
    request(h, Command::Grasp { object: object.into() }, wait)
}

/// The shipped cell's config, pointed at loopback, a temp socket and recorded frames.
pub fn cell_config(dir: &Path, port: u16, dry_run: bool) -> PathBuf {
    let fc = Path::new(env!("CARGO_MANIFEST_DIR")).join("firmware_config");
    let mut t: toml::Table = std::fs::read_to_string(fc.join("graspd.toml")).unwrap().parse().unwrap();
    let abs = |p: &str| toml::Value::String(fc.join(p).display().to_string());
    let set = |t: &mut toml::Table, section: &str, key: &str, v: toml::Value| {
        t[section].as_table_mut().unwrap().insert(key.into(), v);
    };
    set(&mut t, "camera", "source", "recorded".into());
    set(&mut t, "camera", "recorded_dir", abs("recorded"));
    set(&mut t, "model", "package", abs("../target/fixtures/packages/tiny-mlp-fp32"));
    // The random-weight model's boxes are noise: the kind check would refuse every one.
    t["model"].as_table_mut().unwrap().remove("kind_check");
    set(&mut t, "geometry", "intrinsics_path", abs("intrinsics.yaml"));
    set(&mut t, "geometry", "extrinsics_path", abs("extrinsics.yaml"));
    set(&mut t, "arm", "address", "127.0.0.1".into());
    set(&mut t, "arm", "port", (port as i64).into());
    // The fake's fingers stop at a fixed position whatever the model predicted.
    set(&mut t, "arm", "missed_grasp_tolerance_m", 0.085.into());
    std::fs::write(dir.join("pw"), "admin\n").unwrap();
    let mut cred = toml::Table::new();
    cred.insert("password_file".into(), dir.join("pw").display().to_string().into());
    t.insert("credentials".into(), cred.into());
    set(&mut t, "commands", "socket_path", dir.join("control.sock").display().to_string().into());
    t["commands"].as_table_mut().unwrap().remove("socket_group");
    t["commands"]["button"].as_table_mut().unwrap().insert("kind".into(), "none".into());
    set(&mut t, "dry_run", "enabled", dry_run.into());
    set(&mut t, "dry_run", "out_dir", dir.join("out").display().to_string().into());
    let path = dir.join("graspd.toml");
    std::fs::write(&path, toml::to_string(&t).unwrap()).unwrap();
    path
}

/// The cell's observe pose, top-down 22 cm above the table, where the recorded frames were
/// taken: the fake arm rests (and returns Home) there.
pub fn observe_pose() -> graspd::arm::kortex::proto::base::Pose {
    graspd::arm::kortex::proto::base::Pose { x: 0.45, y: 0.0, z: 0.22, theta_x: 180.0, theta_y: 0.0, theta_z: 90.0 }
}

/// A pipeline on a live link to `server`: a motion session and a control session.
pub fn live_pipeline(cfg: &Config, server: &FakeKortexServer, perception: Perception) -> Pipeline {
    let control: std::sync::Arc<dyn graspd::arm::ArmControl> = std::sync::Arc::new(client(cfg, server));
    Pipeline::start(perception, Box::new(client(cfg, server)), cfg.arm.clone(), Some(control), BusyPolicy::Reject, None)
        .unwrap()
}

/// A dry-run pipeline with no arm at all.
pub fn dry_run_pipeline(cfg: &Config, perception: Perception) -> Pipeline {
    let motion = Box::new(graspd::arm::DryRunArm::<KortexClient>::new(None));
    Pipeline::start(perception, motion, cfg.arm.clone(), None, BusyPolicy::Reject, None).unwrap()
}
