//! `graspd doctor`: every stage of the cell checked the way `graspd run` would
//! use it, one row each, so a commissioning engineer sees what is wrong before
//! the first grasp. Nothing here moves the arm.

use std::path::Path;
use std::time::{Duration, Instant};

use crate::config::Config;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    Ok,
    /// Not fatal for the configured mode (e.g. no arm in dry-run).
    Warn,
    Fail,
}

#[derive(Debug, Clone)]
pub struct Check {
    pub name: &'static str,
    pub status: Status,
    pub detail: String,
}

fn row(name: &'static str, r: Result<String, String>, warn_only: bool) -> Check {
    match r {
        Ok(detail) => Check { name, status: Status::Ok, detail },
        Err(detail) => Check { name, status: if warn_only { Status::Warn } else { Status::Fail }, detail },
    }
}

/// Runs every check; the camera frame (if one came) feeds the model warm-up.
pub fn run(config_path: &Path) -> Vec<Check> {
    let cfg = match Config::load(config_path) {
        Ok(c) => c,
        Err(e) => return vec![Check { name: "config", status: Status::Fail, detail: e.to_string() }],
    };
    let mut checks =
        vec![Check { name: "config", status: Status::Ok, detail: format!("{} is valid", config_path.display()) }];
    let dry_run = cfg.dry_run.enabled;

    // Camera: open as configured, one frame.
    let mut frame = None;
    let mut size = None;
    let cam = (|| -> Result<String, String> {
        let mut source = crate::camera::open_source(&cfg.camera).map_err(|e| e.to_string())?;
        let f = source.format();
        size = Some((f.width, f.height));
        let t = Instant::now();
        let got = source.latest(cfg.camera.read_timeout().max(Duration::from_secs(2))).map_err(|e| e.to_string())?;
        frame = Some(got.rgb.clone());
        Ok(format!(
            "{}: {}x{} {:?}, first frame in {:.0?}",
            source.describe(),
            f.width,
            f.height,
            f.pixel_format,
            t.elapsed()
        ))
    })();
    checks.push(row("camera", cam, false));
    if cfg.camera.source == crate::camera::SourceKind::V4l2 {
        let listing = crate::camera::v4l2::doctor(&cfg.camera.device).map(|s| {
            let formats = s.lines().filter(|l| l.to_ascii_lowercase().contains("format")).count();
            format!(
                "{} lines of formats/controls ({} format lines); `graspd doctor --device {}` prints them",
                s.lines().count(),
                formats,
                cfg.camera.device
            )
        });
        checks.push(row("camera modes", listing.map_err(|e| e.to_string()), false));
    }

    // Calibration against the negotiated size.
    let (w, h) = size.unwrap_or((cfg.camera.width, cfg.camera.height));
    let geo = crate::geometry::Geometry::load(&cfg.geometry, w, h)
        .map(|g| {
            format!(
                "{}x{} intrinsics, {:?}, working ROI {}px at ({}, {})",
                g.intrinsics.width,
                g.intrinsics.height,
                g.extrinsics.setup(),
                g.working.side,
                g.working.x0,
                g.working.y0
            )
        })
        .map_err(|e| e.to_string());
    checks.push(row("calibration", geo, false));

    // Model: load and one warm-up query.
    let model = (|| -> Result<String, String> {
        let t = Instant::now();
        let mut m = crate::model::open(&cfg.model).map_err(|e| e.to_string())?;
        let load = t.elapsed();
        let img = match &frame {
            Some(f) => f.clone(),
            None => image::RgbImage::new(cfg.camera.width.max(16), cfg.camera.height.max(16)),
        };
        let working = crate::model::preprocess::working_image(&img, m.working_size());
        let object = cfg.commands.objects.first().cloned().unwrap_or_else(|| "cup".into());
        let t = Instant::now();
        // A refused answer still proves the package runs; only runtime errors fail here.
        let answer = match m.query(&working, &object) {
            Ok(o) => format!("grasp at ({}, {})", o.grasp.x, o.grasp.y),
            Err(e @ (crate::model::ModelError::BoxDecode(_) | crate::model::ModelError::BadOutput(_))) => {
                format!("answer refused ({e})")
            }
            Err(e) => return Err(e.to_string()),
        };
        Ok(format!(
            "{}: loaded in {load:.0?}, warm-up \"{object}\" in {:.0?}: {answer}",
            cfg.model.describe(),
            t.elapsed()
        ))
    })();
    checks.push(row("model", model, false));
    if let Some(package) = &cfg.model.kind_check {
        // Loading runs the package's verify cases: graspd's crops through its module.
        let t = Instant::now();
        let kind = crate::model::kind_check::KindCheck::load(package, cfg.model.kind_check_min_probability)
            .map(|k| {
                format!(
                    "{}: loaded and verified in {:.0?}, kinds {}",
                    package.display(),
                    t.elapsed(),
                    k.kinds().join(", ")
                )
            })
            .map_err(|e| e.to_string());
        checks.push(row("kind check", kind, false));
    }

    // Arm: a session, its state and faults. Read-only.
    let arm = (|| -> Result<String, String> {
        let password = cfg.credentials.resolve().map_err(|e| e.to_string())?;
        let client = crate::arm::connect(&cfg.arm, &cfg.arm.credentials(password)).map_err(|e| e.to_string())?;
        let state = client.get_arm_state().map_err(|e| e.to_string())?;
        let pose = client.get_measured_cartesian_pose().map_err(|e| e.to_string())?;
        let st = crate::arm::ArmState::from_kortex(state.active_state);
        let detail = format!(
            "{}:{} session {:?}, state {st:?}, tool at ({:.3}, {:.3}, {:.3}) m",
            cfg.arm.address,
            cfg.arm.port,
            client.session_id(),
            pose.x,
            pose.y,
            pose.z
        );
        if matches!(st, crate::arm::ArmState::InFault) {
            return Err(format!("{detail}: the arm is in fault (graspd arm clear-faults)"));
        }
        Ok(detail)
    })();
    checks.push(row("arm", arm, dry_run));

    // Control socket: where it will be created, and who may use it.
    let sock = (|| -> Result<String, String> {
        let c = &cfg.commands;
        let dir = c.socket_path.parent().ok_or("socket_path has no parent folder")?;
        if !dir.is_dir() {
            return Err(format!(
                "{} does not exist (systemd's RuntimeDirectory=graspd creates /run/graspd)",
                dir.display()
            ));
        }
        if let Some(g) = &c.socket_group {
            crate::command::socket::group_id(g).map_err(|e| e.to_string())?;
        }
        if c.socket_mode & 0o007 != 0 {
            return Err(format!("mode {:o} lets any local user command the arm", c.socket_mode));
        }
        Ok(format!(
            "{} mode {:o} group {}",
            c.socket_path.display(),
            c.socket_mode,
            c.socket_group.as_deref().unwrap_or("(daemon's)")
        ))
    })();
    checks.push(row("control socket", sock, false));
    checks
}

/// The table `graspd doctor` prints.
pub fn table(checks: &[Check]) -> String {
    let mut s = String::new();
    for c in checks {
        let st = match c.status {
            Status::Ok => "ok",
            Status::Warn => "WARN",
            Status::Fail => "FAIL",
        };
        s += &format!("{:<15} {:<5} {}\n", c.name, st, c.detail);
    }
    s
}
