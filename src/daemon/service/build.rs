//! [`build`]: every stage of `graspd run` from the config: the control (stop) session,
//! the motion session or a dry run, the capture pose, the camera and the model.

use std::sync::Arc;

use super::sources::CommandSource;
use super::watchdog::ping_while_starting;
use super::Stages;
use crate::arm::{ArmControl, ArmMotion};
use crate::daemon::notify::Notifier;
use crate::daemon::pipeline;
use crate::daemon::DaemonError;

/// Every stage from the config: the control (stop) session first, then the motion session
/// (or a dry run), the camera and the model. Reports each step as `STATUS=starting: …`.
pub fn build(cfg: &crate::config::Config, notifier: Arc<Notifier>) -> Result<Stages, DaemonError> {
    use crate::arm::{DryRunArm, KortexClient};
    use crate::geometry::HandEyeSetup;
    use pipeline::CapturePose;

    let _starting = ping_while_starting(&notifier);
    crate::daemon::set_inference_threads(cfg.runtime.inference_threads);
    // The one dry-run switch (Config::load copies it into arm.dry_run).
    let dry_run = cfg.dry_run.enabled;
    // A model that cannot fit is refused before any arm session opens.
    cfg.model.check_memory_budget()?;
    notifier.status(&format!("starting: connecting to the arm at {}", cfg.arm.address));
    let connect = || -> Result<KortexClient, DaemonError> {
        let password = cfg.credentials.resolve()?;
        Ok(crate::arm::connect(&cfg.arm, &cfg.arm.credentials(password))?)
    };
    // The stop/pose session first: without a way to stop, nothing may move.
    let control: Option<Arc<dyn ArmControl>> = match connect() {
        Ok(c) => Some(Arc::new(c)),
        Err(e) if dry_run => {
            log::warn!("dry-run without an arm connection: {e}");
            None
        }
        Err(e) => return Err(e),
    };
    let motion: Box<dyn ArmMotion + Send> =
        if dry_run { Box::new(DryRunArm::<KortexClient>::new(None)) } else { Box::new(connect()?) };
    let capture = match (cfg.geometry.mode, &control) {
        (HandEyeSetup::EyeToHand, Some(c)) => CapturePose::Watched(c.clone()),
        (HandEyeSetup::EyeToHand, None) => CapturePose::NotNeeded,
        (HandEyeSetup::EyeInHand, Some(c)) => CapturePose::Measured(c.clone()),
        (HandEyeSetup::EyeInHand, None) => match &cfg.dry_run.capture_pose {
            Some(p) => CapturePose::Fixed(p.to_pose()?),
            None => return Err(DaemonError::Setup("eye-in-hand needs the arm's pose, and no arm is connected".into())),
        },
    };
    notifier.status("starting: opening the camera");
    let camera = crate::camera::open_source(&cfg.camera)?;
    log::info!("camera: {}", camera.describe());
    notifier.status(&format!("starting: loading model {}", cfg.model.describe()));
    let perception = crate::daemon::build_perception(cfg, camera, capture)?;
    let mut arm = cfg.arm.clone();
    arm.dry_run = dry_run;
    Ok(Stages {
        perception,
        motion,
        control,
        arm,
        busy_policy: cfg.commands.busy_policy,
        records: Some(cfg.dry_run.out_dir.clone()),
        commands: vec![
            CommandSource::control_socket(cfg.commands.clone()),
            CommandSource::push_to_talk(cfg.commands.clone()),
        ],
        notifier,
        remote: match cfg.model.backend {
            crate::model::Backend::Remote => cfg.model.remote.clone(),
            crate::model::Backend::Local => None,
        },
    })
}
