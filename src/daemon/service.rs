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
//! Both worker threads beat a [`Pulse`] while idle (every [`IDLE_BEAT`]) and at
//! each job's start and end; [`Pipeline::check_alive`] reads them for systemd's
//! watchdog, so a thread that hangs (or dies) stops the `WATCHDOG=1` pings.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{bounded, Receiver, RecvTimeoutError, Sender};
use serde::Serialize;

pub use super::liveness::{Liveness, Unresponsive};
use super::liveness::{Pulse, IDLE_BEAT};
use super::notify::Notifier;
use super::pipeline::{self, GraspRecord, Outcome, Perception};
use super::DaemonError;
use crate::arm::motion::GraspTarget;
use crate::arm::{settings::MissedGraspPolicy, ArmControl, ArmError, ArmMotion, ArmSettings, Interrupt, KortexError};
use crate::command::{BusyPolicy, Command, CommandHandler, CommandSettings, Request, Response};

/// Grasp commands that may wait behind the running one (`busy_policy = "queue"`).
pub const QUEUE_CAPACITY: usize = 8;
/// Finished records kept for `wait` replies.
const KEEP_FINISHED: usize = 32;
/// How long `stop` waits for the arm to acknowledge Stop. The frame is on the
/// wire before this starts; a stalled arm must not hold up `stop` or shutdown.
pub const STOP_REPLY_TIMEOUT: Duration = Duration::from_millis(1000);
struct Job {
    id: u64,
    object: String,
    /// The stop epoch when it was accepted: a stop since then cancels it.
    epoch: u64,
}

#[derive(Debug, Clone, Serialize)]
struct Running {
    id: u64,
    object: String,
    stage: &'static str,
    #[serde(skip)]
    cancel: Arc<AtomicBool>,
}

#[derive(Default)]
struct State {
    next_id: u64,
    running: Option<Running>,
    queued: VecDeque<u64>,
    last: Option<GraspRecord>,
    finished: HashMap<u64, GraspRecord>,
    order: VecDeque<u64>,
    /// The job queue's sending end; `None` once shutting down (which ends the
    /// inference loop, and with it the arm loop).
    jobs: Option<Sender<Job>>,
}

struct Shared {
    state: Mutex<State>,
    changed: Condvar,
    stop_epoch: AtomicU64,
    policy: BusyPolicy,
    dry_run: bool,
    /// The control link: a separate session used only for Stop (and capture-pose reads).
    control: Option<Arc<dyn ArmControl>>,
    /// Interrupts the motion link's waits (live arm only).
    interrupt: Option<Interrupt>,
    out_dir: Option<std::path::PathBuf>,
    /// Heartbeats of the inference and the arm thread.
    infer_pulse: Pulse,
    arm_pulse: Pulse,
    /// Where state changes go as `STATUS=` lines (set by `graspd run`).
    notifier: std::sync::OnceLock<Arc<Notifier>>,
}

fn lock(s: &Shared) -> MutexGuard<'_, State> {
    // A panicked worker must not take the stop path down with it.
    s.state.lock().unwrap_or_else(|p| p.into_inner())
}

impl Shared {
    /// Ends a command: its record becomes `last` and answers `wait`, and its
    /// files are (re)written now, with the final outcome.
    fn finish(&self, mut rec: GraspRecord, started: Instant, working: Option<&image::RgbImage>) {
        rec.timings.total_ms = started.elapsed().as_secs_f64() * 1e3;
        log::info!("{}", rec.summary());
        if let Some(out) = &self.out_dir {
            if let Err(e) = super::write_outputs(out, &rec, working) {
                log::warn!("{e}");
            }
        }
        let mut st = lock(self);
        if st.running.as_ref().is_some_and(|r| r.id == rec.id) {
            st.running = None;
        }
        st.queued.retain(|q| *q != rec.id);
        st.order.push_back(rec.id);
        if st.order.len() > KEEP_FINISHED {
            if let Some(old) = st.order.pop_front() {
                st.finished.remove(&old);
            }
        }
        st.finished.insert(rec.id, rec.clone());
        let queued = st.queued.len();
        let line = format!(
            "ready: #{} \"{}\" {}, {queued} queued",
            rec.id,
            rec.object,
            format!("{:?}", rec.outcome).to_lowercase()
        );
        st.last = Some(rec);
        drop(st);
        self.changed.notify_all();
        self.report(|| line);
    }

    fn set_stage(&self, id: u64, stage: &'static str) {
        if let Some(r) = lock(self).running.as_mut().filter(|r| r.id == id) {
            r.stage = stage;
        }
    }

    fn report(&self, status: impl FnOnce() -> String) {
        if let Some(n) = self.notifier.get() {
            n.status(&status());
        }
    }
}

/// The running daemon's command entry point (a [`CommandHandler`]).
#[derive(Clone)]
pub struct DaemonHandle {
    shared: Arc<Shared>,
}

impl DaemonHandle {
    fn grasp(&self, object: String, wait: bool) -> Response {
        let s = &self.shared;
        let id = {
            let mut st = lock(s);
            let busy = st.running.is_some() || !st.queued.is_empty();
            if busy && s.policy == BusyPolicy::Reject {
                let running = st.running.as_ref().map(|r| r.id).or(st.queued.front().copied());
                return Response::error(format!("busy: command #{} is running", running.unwrap_or(0)))
                    .with("running_id", running);
            }
            st.next_id += 1;
            let id = st.next_id;
            let job = Job { id, object: object.clone(), epoch: s.stop_epoch.load(Ordering::SeqCst) };
            let Some(jobs) = st.jobs.as_ref() else {
                return Response::error("graspd is shutting down");
            };
            if jobs.try_send(job).is_err() {
                return Response::error(format!("queue full ({QUEUE_CAPACITY} commands waiting)"));
            }
            st.queued.push_back(id);
            id
        };
        log::info!("command #{id}: grasp \"{object}\"");
        if !wait {
            return Response::ok(Some(id)).with("object", object);
        }
        let mut st = lock(s);
        loop {
            if let Some(rec) = st.finished.get(&id) {
                let ok = rec.outcome == Outcome::Succeeded;
                let mut r = if ok { Response::ok(Some(id)) } else { Response::error(rec.summary()) };
                r.id = Some(id);
                return r.with("result", rec);
            }
            st = s.changed.wait(st).unwrap_or_else(|p| p.into_inner());
        }
    }

    /// Stops now: cancels the running command, drops the queue, sends Kortex Stop.
    pub fn stop(&self) -> Response {
        let s = &self.shared;
        s.stop_epoch.fetch_add(1, Ordering::SeqCst);
        let (running, dropped) = {
            let st = lock(s);
            if let Some(r) = &st.running {
                r.cancel.store(true, Ordering::SeqCst);
            }
            // Under the state lock, so the arm thread cannot re-arm the link
            // between the cancel and the interrupt.
            if let Some(i) = &s.interrupt {
                i.raise();
            }
            (
                st.running.as_ref().map(|r| r.id),
                st.queued.iter().filter(|q| Some(**q) != st.running.as_ref().map(|r| r.id)).count(),
            )
        };
        let mut resp = Response::ok(running).with("dropped_queued", dropped);
        match &s.control {
            Some(control) => match control.stop_now(STOP_REPLY_TIMEOUT) {
                Ok(()) => resp = resp.with("arm", "Stop sent"),
                Err(e @ ArmError::Kortex(KortexError::Timeout { .. })) => {
                    log::error!("stop: the arm did not acknowledge Stop: {e}");
                    resp = Response::error(format!("Kortex Stop sent, but the arm did not acknowledge it: {e}"))
                        .with("cancelled_id", running);
                }
                Err(e) => {
                    log::error!("stop: Kortex Stop failed: {e}");
                    resp = Response::error(format!("Kortex Stop failed: {e}")).with("cancelled_id", running);
                }
            },
            None => resp = resp.with("arm", if s.dry_run { "dry-run: nothing moving" } else { "no arm link" }),
        }
        // A stop that cancelled something is worth a warning; an idle one (every
        // shutdown sends one) is not.
        if running.is_some() || dropped > 0 {
            log::warn!("stop: cancelled {running:?}, dropped {dropped} queued");
        } else {
            log::info!("stop: nothing was running");
        }
        resp
    }

    fn status(&self) -> Response {
        let st = lock(&self.shared);
        let state = if st.running.is_some() { "running" } else { "idle" };
        Response::ok(None)
            .with("state", state)
            .with("running", st.running.clone())
            .with("queued", st.queued.len())
            .with("dry_run", self.shared.dry_run)
            .with("last_id", st.last.as_ref().map(|r| r.id))
    }

    fn last(&self) -> Response {
        match &lock(&self.shared).last {
            Some(r) => Response::ok(Some(r.id)).with("result", r),
            None => Response::error("no command has finished yet"),
        }
    }

    /// Blocks until command `id` has finished (for tests and `dry-run`-style callers).
    pub fn wait_for(&self, id: u64, timeout: Duration) -> Option<GraspRecord> {
        let deadline = Instant::now() + timeout;
        let mut st = lock(&self.shared);
        loop {
            if let Some(r) = st.finished.get(&id) {
                return Some(r.clone());
            }
            let left = deadline.checked_duration_since(Instant::now())?;
            st = self.shared.changed.wait_timeout(st, left).unwrap_or_else(|p| p.into_inner()).0;
        }
    }
}

impl CommandHandler for DaemonHandle {
    fn handle(&self, request: Request) -> Response {
        match request.command {
            Command::Grasp { object } => {
                let r = self.grasp(object, request.wait);
                match request.corrected_from {
                    Some(from) => r.with("corrected_from", from),
                    None => r,
                }
            }
            Command::Stop => self.stop(),
            Command::Status => self.status(),
            Command::Last => self.last(),
        }
    }
}

/// The pipeline threads (no command inputs): what tests drive through [`DaemonHandle`].
pub struct Pipeline {
    pub handle: DaemonHandle,
    threads: Vec<JoinHandle<()>>,
}

struct ArmJob {
    rec: GraspRecord,
    target: GraspTarget,
    cancel: Arc<AtomicBool>,
    /// When the command left the queue: `total_ms` counts from here.
    started: Instant,
    working: Option<image::RgbImage>,
    /// Answered with the record when the arm thread hands it back for a retry (a missed
    /// grasp under `missed_grasp = "retry"`), else with `None` once it is finished.
    done: Sender<Option<GraspRecord>>,
    retry: bool,
}

impl Pipeline {
    /// Starts the inference and arm threads around built stages: `motion` moves the arm
    /// (a live link, or a dry run that only records), `control` is the stop path's link
    /// (`None`: nothing to stop, a dry run without an arm).
    pub fn start(
        mut perception: Perception,
        mut motion: Box<dyn ArmMotion + Send>,
        arm_settings: ArmSettings,
        control: Option<Arc<dyn ArmControl>>,
        policy: BusyPolicy,
        out_dir: Option<std::path::PathBuf>,
    ) -> Result<Pipeline, DaemonError> {
        let (jobs_tx, jobs_rx): (Sender<Job>, Receiver<Job>) = bounded(QUEUE_CAPACITY);
        let dry_run = motion.is_dry_run();
        let interrupt = motion.interrupt();
        let missed_policy = arm_settings.missed_grasp;
        let shared = Arc::new(Shared {
            interrupt,
            state: Mutex::new(State { jobs: Some(jobs_tx), ..State::default() }),
            changed: Condvar::new(),
            stop_epoch: AtomicU64::new(0),
            policy,
            dry_run,
            control,
            out_dir,
            infer_pulse: Pulse::new(),
            arm_pulse: Pulse::new(),
            notifier: std::sync::OnceLock::new(),
        });
        // One grasp in flight: the next perception waits until the arm is done (an
        // eye-in-hand camera must not look while the arm moves).
        let (arm_tx, arm_rx) = bounded::<ArmJob>(1);

        let s = shared.clone();
        let inference = std::thread::Builder::new()
            .name("graspd-infer".into())
            .spawn(move || {
                loop {
                    let job = match jobs_rx.recv_timeout(IDLE_BEAT) {
                        Ok(job) => job,
                        Err(RecvTimeoutError::Timeout) => {
                            s.infer_pulse.beat(None);
                            continue;
                        }
                        Err(RecvTimeoutError::Disconnected) => break,
                    };
                    s.infer_pulse.beat(Some("perception"));
                    let started = Instant::now();
                    let cancel = Arc::new(AtomicBool::new(false));
                    let mut rec = GraspRecord::new(job.id, &job.object, dry_run);
                    {
                        let mut st = lock(&s);
                        st.queued.retain(|q| *q != job.id);
                        if job.epoch != s.stop_epoch.load(Ordering::SeqCst) {
                            drop(st);
                            rec.outcome = Outcome::Stopped;
                            rec.reason = Some("stopped before it started".into());
                            s.finish(rec, started, None);
                            continue;
                        }
                        st.running = Some(Running {
                            id: job.id,
                            object: job.object.clone(),
                            stage: "perception",
                            cancel: cancel.clone(),
                        });
                    }
                    let mut attempt = 0;
                    loop {
                        attempt += 1;
                        s.report(|| format!("grasping \"{}\" (#{}): perception", job.object, job.id));
                        let (target, working) = perception.perceive(&mut rec);
                        s.infer_pulse.beat(None);
                        match target {
                            Some(target) if !cancel.load(Ordering::SeqCst) => {
                                s.set_stage(job.id, "arm");
                                s.report(|| format!("grasping \"{}\" (#{}): moving the arm", job.object, job.id));
                                let (done_tx, done_rx) = bounded(1);
                                let retry = attempt == 1 && missed_policy == MissedGraspPolicy::Retry;
                                let job_out = ArmJob {
                                    rec,
                                    target,
                                    cancel: cancel.clone(),
                                    started,
                                    working,
                                    done: done_tx,
                                    retry,
                                };
                                if arm_tx.send(job_out).is_err() {
                                    log::error!("arm thread is gone");
                                    return;
                                }
                                // Waiting on the arm is not a hang of this thread (the arm
                                // thread's own pulse covers the motion): keep beating.
                                let answer = loop {
                                    match done_rx.recv_timeout(IDLE_BEAT) {
                                        Err(RecvTimeoutError::Timeout) => s.infer_pulse.beat(None),
                                        Ok(answer) => break answer,
                                        Err(RecvTimeoutError::Disconnected) => break None,
                                    }
                                };
                                if let Some(missed) = answer {
                                    log::warn!(
                                        "#{}: missed ({}); retrying once with the next frame",
                                        job.id,
                                        missed.reason.as_deref().unwrap_or("")
                                    );
                                    rec = GraspRecord::new(job.id, &job.object, dry_run);
                                    rec.reason =
                                        missed.reason.map(|r| format!("retried once after a missed grasp ({r})"));
                                    continue;
                                }
                            }
                            Some(_) => {
                                rec.outcome = Outcome::Stopped;
                                rec.reason = Some("stopped before the arm moved".into());
                                s.finish(rec, started, working.as_ref());
                            }
                            None => s.finish(rec, started, working.as_ref()),
                        }
                        break;
                    }
                }
            })
            .map_err(|source| DaemonError::Thread { thread: "inference", source })?;

        let s = shared.clone();
        let arm = std::thread::Builder::new()
            .name("graspd-arm".into())
            .spawn(move || {
                loop {
                    let mut job = match arm_rx.recv_timeout(IDLE_BEAT) {
                        Ok(job) => job,
                        Err(RecvTimeoutError::Timeout) => {
                            s.arm_pulse.beat(None);
                            continue;
                        }
                        Err(RecvTimeoutError::Disconnected) => break,
                    };
                    s.arm_pulse.beat(Some("a grasp sequence"));
                    // Re-arm the motion link for this command, unless a stop has
                    // already cancelled it (stop sets both under the state lock).
                    if let Some(i) = &s.interrupt {
                        let _st = lock(&s);
                        if !job.cancel.load(Ordering::SeqCst) {
                            i.clear();
                        }
                    }
                    pipeline::execute(&mut *motion, &job.target, &arm_settings, &job.cancel, &mut job.rec);
                    s.arm_pulse.beat(None);
                    if job.retry && job.rec.outcome == Outcome::Missed {
                        let _ = job.done.send(Some(job.rec));
                        continue;
                    }
                    s.finish(job.rec, job.started, job.working.as_ref());
                    let _ = job.done.send(None);
                }
            })
            .map_err(|source| DaemonError::Thread { thread: "arm", source })?;

        Ok(Pipeline { handle: DaemonHandle { shared }, threads: vec![inference, arm] })
    }

    /// Sends the pipeline's state changes (a grasp starts, moves the arm, ends) to
    /// `notifier` as `STATUS=` lines. Set once; later calls are ignored.
    pub fn report_to(&self, notifier: Arc<Notifier>) {
        let _ = self.handle.shared.notifier.set(notifier);
    }

    /// Whether the inference and the arm thread are running and not stuck: each must
    /// have beaten within `limits` for what it is doing.
    pub fn check_alive(&self, limits: &Liveness) -> Result<(), Unresponsive> {
        let s = &self.handle.shared;
        for ((thread, pulse), handle) in
            [("inference", &s.infer_pulse), ("arm", &s.arm_pulse)].into_iter().zip(&self.threads)
        {
            if handle.is_finished() {
                return Err(Unresponsive::Exited { thread });
            }
            let beat = pulse.read();
            let secs = beat.at.elapsed().as_secs_f64();
            match beat.busy {
                None if beat.at.elapsed() > limits.idle => return Err(Unresponsive::Silent { thread, secs }),
                Some(stage) => {
                    let limit = if thread == "arm" { limits.arm } else { limits.perception };
                    if beat.at.elapsed() > limit {
                        return Err(Unresponsive::Stuck { thread, stage, secs, limit_s: limit.as_secs_f64() });
                    }
                }
                None => {}
            }
        }
        Ok(())
    }

    /// Pings systemd's watchdog at half its timeout while [`Pipeline::check_alive`]
    /// passes, until `until` is set. A failed check sends no ping (systemd then
    /// restarts the service) and says why in `STATUS=` and the log. Without a
    /// watchdog it only waits for `until`.
    pub fn supervise(&self, notifier: &Notifier, limits: &Liveness, until: &AtomicBool) {
        let every = notifier.watchdog_timeout().map(|t| t / 2);
        let mut next = Instant::now();
        let mut failing = false;
        while !until.load(Ordering::SeqCst) {
            if let Some(every) = every.filter(|_| Instant::now() >= next) {
                next = Instant::now() + every;
                match self.check_alive(limits) {
                    Ok(()) => {
                        if failing {
                            log::warn!("watchdog: the pipeline responds again");
                            failing = false;
                        }
                        notifier.watchdog();
                    }
                    Err(e) => {
                        if !failing {
                            log::error!("watchdog: {e}; not telling systemd the daemon works");
                            notifier.status(&format!("unresponsive: {e}"));
                            failing = true;
                        }
                    }
                }
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Stops the arm, lets the running command end, and joins the threads.
    pub fn shutdown(self) {
        // Close the queue first, so no grasp slips in after the stop.
        lock(&self.handle.shared).jobs = None;
        self.handle.stop();
        for t in self.threads {
            let _ = t.join();
        }
    }
}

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

/// What a started command source leaves behind: called once, at shutdown, after the
/// pipeline has stopped the arm.
pub type StopSource = Box<dyn FnOnce() + Send>;

/// One input of commands (the control socket, push-to-talk…), started by [`run`] with the
/// daemon's handler once the pipeline threads run, before READY.
pub struct CommandSource {
    start: StartSource,
}

/// Starts a command source with the daemon's handler; returns how to stop it.
type StartSource = Box<dyn FnOnce(Arc<dyn CommandHandler>) -> Result<StopSource, DaemonError> + Send>;

impl CommandSource {
    /// A source from its start function, which returns how to stop it.
    pub fn new(
        start: impl FnOnce(Arc<dyn CommandHandler>) -> Result<StopSource, DaemonError> + Send + 'static,
    ) -> CommandSource {
        CommandSource { start: Box::new(start) }
    }

    /// The control socket (and its stop datagram socket) at `settings.socket_path`.
    pub fn control_socket(settings: CommandSettings) -> CommandSource {
        CommandSource::new(move |handler| {
            let server = crate::command::socket::ControlServer::from_settings(&settings, handler)?;
            log::info!("control socket at {}", server.socket_path().display());
            Ok(Box::new(move || server.shutdown()))
        })
    }

    /// Push-to-talk as `settings.button` describes it (nothing when there is no button).
    pub fn push_to_talk(settings: CommandSettings) -> CommandSource {
        CommandSource::new(move |handler| {
            let done = Arc::new(AtomicBool::new(false));
            let thread = crate::command::ptt::spawn_push_to_talk(&settings, handler, done.clone())?;
            Ok(Box::new(move || {
                done.store(true, Ordering::SeqCst);
                if let Some(t) = thread {
                    let _ = t.join();
                }
            }))
        })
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

/// Pings systemd's watchdog while start-up runs (loading a model can take longer
/// than the watchdog timeout; TimeoutStartSec= bounds start-up itself). Stops when dropped.
struct StartupPings(Option<(Arc<AtomicBool>, JoinHandle<()>)>);

impl Drop for StartupPings {
    fn drop(&mut self) {
        if let Some((done, t)) = self.0.take() {
            done.store(true, Ordering::SeqCst);
            let _ = t.join();
        }
    }
}

fn ping_while_starting(notifier: &Arc<Notifier>) -> StartupPings {
    StartupPings(spawn_startup_pings(notifier))
}

fn spawn_startup_pings(notifier: &Arc<Notifier>) -> Option<(Arc<AtomicBool>, JoinHandle<()>)> {
    let every = notifier.watchdog_timeout()? / 2;
    let done = Arc::new(AtomicBool::new(false));
    let (n, d) = (notifier.clone(), done.clone());
    let t = std::thread::Builder::new()
        .name("graspd-startping".into())
        .spawn(move || {
            let mut next = Instant::now();
            while !d.load(Ordering::SeqCst) {
                if Instant::now() >= next {
                    n.watchdog();
                    next += every;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        })
        .ok()?;
    Some((done, t))
}

/// Every stage from the config: the control (stop) session first, then the motion session
/// (or a dry run), the camera and the model. Reports each step as `STATUS=starting: …`.
pub fn build(cfg: &crate::config::Config, notifier: Arc<Notifier>) -> Result<Stages, DaemonError> {
    use crate::arm::{DryRunArm, KortexClient};
    use crate::geometry::HandEyeSetup;
    use pipeline::CapturePose;

    let _starting = ping_while_starting(&notifier);
    super::set_inference_threads(cfg.runtime.inference_threads);
    // The one dry-run switch (Config::load copies it into arm.dry_run).
    let dry_run = cfg.dry_run.enabled;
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
        (HandEyeSetup::EyeToHand, _) => CapturePose::NotNeeded,
        (HandEyeSetup::EyeInHand, Some(c)) => CapturePose::Measured(c.clone()),
        (HandEyeSetup::EyeInHand, None) => match &cfg.dry_run.capture_pose {
            Some(p) => CapturePose::Fixed(p.to_pose()?),
            None => return Err(DaemonError::Setup("eye-in-hand needs the arm's pose, and no arm is connected".into())),
        },
    };
    notifier.status("starting: opening the camera");
    let camera = crate::camera::open_source(&cfg.camera)?;
    log::info!("camera: {}", camera.describe());
    notifier.status(&format!("starting: loading model {}", cfg.model.package.display()));
    let perception = super::build_perception(cfg, camera, capture)?;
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
    })
}

fn serve(stages: Stages, shutdown: &Shutdown) -> Result<(), DaemonError> {
    let Stages { mut perception, motion, control, arm, busy_policy, records, commands, notifier } = stages;
    let starting = ping_while_starting(&notifier);
    notifier.status("starting: model warm-up query");
    // One warm-up query, so the first operator command does not pay libtorch's
    // first-call costs (allocator, kernel selection).
    let t = Instant::now();
    let side = perception.model.working_size();
    let blank = image::RgbImage::from_pixel(side, side, image::Rgb([128, 128, 128]));
    // A blank image holds no cup: an error answer is expected; the query ran.
    let _ = perception.model.query(&blank, "cup");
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
    notifier.ready(&format!("ready{mode}: model warm-up query took {:.0} ms", warm_up.as_secs_f64() * 1e3));
    pipeline.supervise(&notifier, &limits, &shutdown.0);
    log::info!("shutting down: stopping the arm, refusing new commands");
    notifier.stopping("stopping: sending Stop to the arm, refusing new commands");
    // Stop first: a wait in progress must not hold Stop up behind the sources' shutdown.
    pipeline.shutdown();
    sources.into_iter().for_each(|stop| stop());
    Ok(())
}
