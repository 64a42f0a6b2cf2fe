//! `graspd run`: the daemon.
//!
//! Threads and the channels between them, with their policies:
//! - **control socket** (one thread per client, in `command::socket`) and
//!   **push-to-talk** call [`DaemonHandle::handle`];
//! - grasp commands go into a **bounded job queue**: while one runs, another is
//!   answered "busy" with the running id (`busy_policy = "reject"`) or queued
//!   (`"queue"`, at most [`QUEUE_CAPACITY`]);
//! - the **inference thread** owns the camera (whose own capture thread keeps only
//!   the latest frame), the model (loaded once at start-up) and the geometry;
//! - the **arm thread** owns the motion link and runs one checked grasp sequence
//!   at a time, then hands the record back;
//! - **stop** never queues: it marks the running command cancelled (the arm
//!   interlock refuses its next motion), interrupts whatever wait the motion link
//!   is in (ACTION_END, a reply, the gripper), drops queued ones and sends Stop on
//!   the control link ([`ArmControl`], a second Kortex session of its own), so it goes
//!   through while the motion session waits on an action, or on a link that has stalled.
//!
//! [`run`] takes the built parts ([`Stages`]) and a [`Shutdown`] signal and serves until
//! the signal is raised; [`run_from_config`] builds the stages from the config
//! ([`build`]) and raises the signal on SIGTERM/SIGINT.
//!
//! Both worker threads beat a [`Pulse`](super::liveness::Pulse) while idle (every
//! [`IDLE_BEAT`](super::liveness::IDLE_BEAT)) and at
//! each job's start and end; [`Pipeline::check_alive`] reads them for systemd's
//! watchdog, so a thread that hangs (or dies) stops the `WATCHDOG=1` pings.
//!
//! - `state`: what the handle and the threads share (queue, running, finished records,
//!   stop epoch, pulses) behind one lock;
//! - `handle`: the command policy, [`DaemonHandle`] (grasp and the busy policy, stop,
//!   status, last, wait);
//! - `worker`: [`Pipeline`], the inference and the arm thread, their start and shutdown;
//! - `watchdog`: [`Pipeline::check_alive`], [`Pipeline::supervise`] and the start-up pings;
//! - `sources`: [`CommandSource`], the control socket and push-to-talk;
//! - `build`: [`build`], the stages from the config;
//! - here: [`Stages`], [`Shutdown`], [`run`], [`run_from_config`].

mod build;
mod handle;
pub mod remote_watch;
mod sources;
mod state;
mod watchdog;
mod worker;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

pub use super::liveness::{Liveness, Unresponsive};
use super::notify::Notifier;
use super::pipeline::Perception;
use super::DaemonError;
use crate::arm::{ArmControl, ArmMotion, ArmSettings};
use crate::command::{BusyPolicy, CommandHandler};
pub use build::build;
pub use handle::{DaemonHandle, QUEUE_CAPACITY, STOP_REPLY_TIMEOUT};
pub use sources::{CommandSource, StopSource};
use watchdog::ping_while_starting;
pub use worker::Pipeline;

/// Tells [`run`] to stop serving. A flag, set from any thread by [`Shutdown::trigger`] or
/// by SIGTERM/SIGINT once [`Shutdown::on_signals`] has installed the handlers.
#[derive(Debug, Clone, Default)]
pub struct Shutdown(Arc<AtomicBool>);

impl Shutdown {
    pub fn new() -> Shutdown {
        Shutdown::default()
    }

    pub fn trigger(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    pub fn is_triggered(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }

    /// SIGTERM and SIGINT trigger this shutdown; a second one while it is under way exits
    /// at once with status 130 (the operator means it). The handlers only store to the flag
    /// (signal-hook's, async-signal-safe).
    pub fn on_signals(&self) -> std::io::Result<()> {
        use signal_hook::consts::{SIGINT, SIGTERM};
        for signal in [SIGTERM, SIGINT] {
            // The exit first: it sees the flag as the previous signal left it.
            signal_hook::flag::register_conditional_shutdown(signal, 130, self.0.clone())?;
            signal_hook::flag::register(signal, self.0.clone())?;
        }
        Ok(())
    }
}

/// Every part of `graspd run`, built: by [`build`] from the config, or by a test from fakes.
pub struct Stages {
    /// Camera, model (loaded, not yet warmed up: [`run`] does that), geometry, capture pose.
    pub perception: Perception,
    /// The motion link: a Kortex session, or a dry run that records and sends nothing.
    pub motion: Box<dyn ArmMotion + Send>,
    /// The stop path's link (stop, capture-pose reads); `None` only for a dry run without an arm.
    pub control: Option<Arc<dyn ArmControl>>,
    pub arm: ArmSettings,
    pub busy_policy: BusyPolicy,
    /// Where each command's record goes (`grasp-N.json` and the annotated image); `None`: nowhere.
    pub records: Option<std::path::PathBuf>,
    /// Started in order before READY, stopped in order after the arm is stopped.
    pub commands: Vec<CommandSource>,
    /// systemd's notify socket ([`Notifier::disabled`] outside systemd).
    pub notifier: Arc<Notifier>,
    /// The remote model's server, watched for STATUS while serving ([`remote_watch`]); `None`: a local model.
    pub remote: Option<crate::model::remote::RemoteSettings>,
}

/// Serves commands with built `stages` until `shutdown` is triggered, then stops the arm,
/// lets the running command end, stops the command sources and returns. Under systemd it
/// says `READY=1` once the model has answered a warm-up query and every command source is
/// up, keeps `STATUS=` current, pings the watchdog while the worker threads respond, and
/// says `STOPPING=1` on the way out.
pub fn run(stages: Stages, shutdown: &Shutdown) -> Result<(), DaemonError> {
    let notifier = stages.notifier.clone();
    let result = serve(stages, shutdown);
    if let Err(e) = &result {
        notifier.status(&format!("failed: {e}"));
    }
    result
}

/// `graspd run`: builds the stages from the config, raises the shutdown on SIGTERM/SIGINT,
/// and [`run`]s them.
pub fn run_from_config(cfg: &crate::config::Config) -> Result<(), DaemonError> {
    let notifier = Arc::new(match Notifier::from_env() {
        Ok(n) => n,
        Err(e) => {
            log::warn!("not notifying systemd: {e}");
            Notifier::disabled()
        }
    });
    let stages = match build(cfg, notifier.clone()) {
        Ok(s) => s,
        Err(e) => {
            notifier.status(&format!("failed: {e}"));
            return Err(e);
        }
    };
    let shutdown = Shutdown::new();
    if let Err(e) = shutdown.on_signals() {
        let e = DaemonError::Signals(e);
        notifier.status(&format!("failed: {e}"));
        return Err(e);
    }
    run(stages, &shutdown)
}

fn serve(stages: Stages, shutdown: &Shutdown) -> Result<(), DaemonError> {
    let Stages { mut perception, motion, control, arm, busy_policy, records, commands, notifier, remote } = stages;
    let starting = ping_while_starting(&notifier);
    notifier.status("starting: model warm-up query");
    // One warm-up query, so the first operator command does not pay libtorch's
    // first-call costs (allocator, kernel selection).
    let t = Instant::now();
    let side = perception.model.working_size();
    let blank = image::RgbImage::from_pixel(side, side, image::Rgb([128, 128, 128]));
    // A blank image holds no cup: an error answer is expected; the query ran.
    // A remote model's server may be down at start: graspd serves anyway (every command is
    // refused naming the server until it answers), and says so in STATUS.
    let server_down = match perception.model.query(&blank, "cup") {
        Err(e @ crate::model::ModelError::Remote { .. }) => {
            log::warn!("{e}: commands are refused until it answers");
            format!("; {e}: commands are refused until it answers")
        }
        _ => String::new(),
    };
    let warm_up = t.elapsed();
    log::info!("model warm-up query in {warm_up:.0?}");
    let dry_run = motion.is_dry_run();
    let limits = Liveness::for_arm(&arm);
    let pipeline = Pipeline::start(perception, motion, arm, control, busy_policy, records)?;
    pipeline.report_to(notifier.clone());
    let handler: Arc<dyn CommandHandler> = Arc::new(pipeline.handle.clone());
    let mut sources: Vec<StopSource> = Vec::new();
    for source in commands {
        match (source.start)(handler.clone()) {
            Ok(stop) => sources.push(stop),
            Err(e) => {
                pipeline.shutdown();
                sources.into_iter().for_each(|stop| stop());
                return Err(e);
            }
        }
    }
    let mode = if dry_run { " (dry-run: no motion is sent)" } else { "" };
    log::info!("graspd ready{mode}");
    drop(starting);
    notifier
        .ready(&format!("ready{mode}: model warm-up query took {:.0} ms{server_down}", warm_up.as_secs_f64() * 1e3));
    let _watch = remote.map(|r| remote_watch::watch(r, notifier.clone(), server_down.is_empty()));
    pipeline.supervise(&notifier, &limits, &shutdown.0);
    log::info!("shutting down: stopping the arm, refusing new commands");
    notifier.stopping("stopping: sending Stop to the arm, refusing new commands");
    // Stop first: a wait in progress must not hold Stop up behind the sources' shutdown.
    pipeline.shutdown();
    sources.into_iter().for_each(|stop| stop());
    Ok(())
}
