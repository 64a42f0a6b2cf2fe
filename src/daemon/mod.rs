//! The pipeline that joins the stages: threads, channels, per-command results.
//!
//! * [`pipeline`]: one command, stage by stage, into a [`pipeline::GraspRecord`];
//! * [`service`]: `graspd run`: the threads, the command policy, the command sources and
//!   the shutdown signal ([`service::run`] over built [`service::Stages`]);
//! * [`doctor`]: every stage of the cell checked before the first grasp.
//! * [`notify`]: the sd_notify protocol (READY, STATUS, WATCHDOG, STOPPING) for systemd.

pub mod doctor;
pub mod liveness;
pub mod notify;
pub mod pipeline;
pub mod record;
pub mod service;

use std::path::{Path, PathBuf};
use std::time::Duration;

use crate::arm::{DryRunArm, KortexClient};
use crate::config::Config;
use crate::geometry::{Geometry, HandEyeSetup};
use crate::model::kind_check::KindCheck;
use pipeline::{CapturePose, GraspRecord, Perception};

#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    #[error(transparent)]
    Camera(#[from] crate::camera::CameraError),
    #[error(transparent)]
    Model(#[from] crate::model::ModelError),
    #[error(transparent)]
    Geometry(#[from] crate::geometry::GeometryError),
    #[error(transparent)]
    Arm(#[from] crate::arm::ArmError),
    #[error(transparent)]
    Command(#[from] crate::command::CommandError),
    /// A configuration that cannot run (the text says which settings disagree).
    #[error("{0}")]
    Setup(String),
    /// A worker thread could not be spawned.
    #[error("cannot start the {thread} thread: {source}")]
    Thread {
        thread: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot install the SIGTERM/SIGINT handlers: {0}")]
    Signals(#[source] std::io::Error),
    #[error("writing {path}: {source}")]
    Output {
        path: PathBuf,
        #[source]
        source: OutputError,
    },
}

/// Why a grasp output file could not be written.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error(transparent)]
    Io(#[from] std::io::Error),
    #[error(transparent)]
    Image(#[from] image::ImageError),
    #[error(transparent)]
    Json(#[from] serde_json::Error),
}

/// Camera, model and geometry as the config describes them, around a given frame source.
pub fn build_perception(
    cfg: &Config,
    camera: Box<dyn crate::camera::FrameSource>,
    capture: CapturePose,
) -> Result<Perception, DaemonError> {
    let fmt = camera.format();
    let geometry = Geometry::load(&cfg.geometry, fmt.width, fmt.height)?;
    if cfg.geometry.working_size != 416 && cfg.geometry.working_size != 0 {
        log::warn!("geometry.working_size {} differs from VCoT's 416", cfg.geometry.working_size);
    }
    let bytes = cfg.model.check_memory_budget()?;
    match cfg.model.backend {
        crate::model::Backend::Local => log::info!(
            "loading model package {} ({:.1} MiB of weights)",
            cfg.model.package.display(),
            bytes as f64 / crate::model::MIB
        ),
        crate::model::Backend::Remote => log::info!("model: {}", cfg.model.describe()),
    }
    let model = crate::model::open(&cfg.model)?;
    if model.working_size() != cfg.geometry.working_size {
        return Err(DaemonError::Setup(format!(
            "the model's working size is {} but geometry.working_size is {}",
            model.working_size(),
            cfg.geometry.working_size
        )));
    }
    Ok(Perception {
        camera,
        model,
        geometry,
        capture,
        frame_timeout: cfg.camera.read_timeout().max(Duration::from_millis(100)),
        grasp_box_margin: cfg.model.grasp_box_margin,
        kind_check: load_kind_check(&cfg.model)?,
    })
}

/// The kind check `[model] kind_check` names, loaded (none when it names none).
pub fn load_kind_check(model: &crate::model::ModelSettings) -> Result<Option<KindCheck>, DaemonError> {
    let Some(package) = &model.kind_check else { return Ok(None) };
    log::info!("loading the kind check {}", package.display());
    Ok(Some(KindCheck::load(package, model.kind_check_min_probability)?))
}

/// Sets libtorch's thread count from `[runtime]` (0 = leave libtorch's default).
pub fn set_inference_threads(_n: usize) {
    #[cfg(feature = "libtorch")]
    if _n > 0 {
        tch::set_num_threads(_n as i32);
    }
}

/// Writes `<out>/grasp-<id>.png` (annotated working image) and `<out>/grasp-<id>.json`.
pub fn write_outputs(
    out: &Path,
    rec: &GraspRecord,
    working: Option<&image::RgbImage>,
) -> Result<Vec<PathBuf>, DaemonError> {
    fn err<E: Into<OutputError>>(path: &Path) -> impl FnOnce(E) -> DaemonError + '_ {
        move |e| DaemonError::Output { path: path.to_path_buf(), source: e.into() }
    }
    std::fs::create_dir_all(out).map_err(err(out))?;
    let mut written = Vec::new();
    if let Some(w) = working {
        let img = crate::annotate::annotate(w, rec.bbox.as_ref(), rec.crop.as_ref(), rec.grasp_working.as_ref());
        let p = out.join(format!("grasp-{}.png", rec.id));
        img.save(&p).map_err(err(&p))?;
        written.push(p);
    }
    let p = out.join(format!("grasp-{}.json", rec.id));
    let json = serde_json::to_string_pretty(rec).map_err(err(&p))?;
    std::fs::write(&p, json + "\n").map_err(err(&p))?;
    written.push(p);
    Ok(written)
}

/// `graspd dry-run`: one grasp on the configured recorded frames, with the arm
/// link in dry-run (motions recorded, none sent, no arm needed).
pub fn dry_run(cfg: &Config, text: &str) -> Result<(GraspRecord, Vec<PathBuf>), DaemonError> {
    let parser = crate::command::UtteranceParser::from_settings(&cfg.commands);
    let object = match parser.parse(text).or_else(|_| parser.parse_object(text))?.command {
        crate::command::Command::Grasp { object } => object,
        other => return Err(DaemonError::Setup(format!("dry-run runs grasps; \"{text}\" is {other:?}"))),
    };
    let camera = crate::camera::RecordedSource::open(&cfg.dry_run.frames, true)?;
    let capture = match cfg.geometry.mode {
        HandEyeSetup::EyeToHand => CapturePose::NotNeeded,
        HandEyeSetup::EyeInHand => match &cfg.dry_run.capture_pose {
            Some(p) => CapturePose::Fixed(p.to_pose()?),
            None => return Err(DaemonError::Setup(
                "an eye-in-hand camera needs [dry_run] capture_pose: the tool pose the recorded frames were taken at"
                    .into(),
            )),
        },
    };
    set_inference_threads(cfg.runtime.inference_threads);
    let mut perception = build_perception(cfg, Box::new(camera), capture)?;
    let mut link = DryRunArm::<KortexClient>::new(None);
    let stopped = std::sync::atomic::AtomicBool::new(false);
    let mut arm_settings = cfg.arm.clone();
    arm_settings.dry_run = true;

    let t = std::time::Instant::now();
    let mut rec = GraspRecord::new(1, &object, true);
    let (target, working) = perception.perceive(&mut rec);
    if let Some(target) = target {
        pipeline::execute(&mut link, &target, &arm_settings, &stopped, &mut rec, None);
    }
    rec.timings.total_ms = t.elapsed().as_secs_f64() * 1e3;
    let written = write_outputs(&cfg.dry_run.out_dir, &rec, working.as_ref())?;
    Ok((rec, written))
}
