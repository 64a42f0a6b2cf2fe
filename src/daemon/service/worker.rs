//! The pipeline threads: [`Pipeline::start`] spawns the inference thread (the job queue
//! in, perception, one grasp at a time out to the arm; a missed grasp retried once under
//! `missed_grasp = "retry"`) and the arm thread (one checked grasp sequence at a time,
//! the record handed back); [`Pipeline::shutdown`] closes the queue, stops and joins them.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::Instant;

use crossbeam_channel::{bounded, Receiver, RecvTimeoutError, Sender};

use super::handle::{DaemonHandle, QUEUE_CAPACITY};
use super::state::{lock, Job, Running, Shared, State};
use crate::arm::motion::{GraspTarget, HeldCheck};
use crate::arm::{settings::MissedGraspPolicy, ArmControl, ArmMotion, ArmSettings};
use crate::command::BusyPolicy;
use crate::daemon::liveness::{Pulse, IDLE_BEAT, LIFT_LOOK_TIMEOUT};
use crate::daemon::notify::Notifier;
use crate::daemon::pipeline::{self, FirstLook, GraspRecord, LiftCheck, LiftLook, Outcome, Perception};
use crate::daemon::DaemonError;

/// The pipeline threads (no command inputs): what tests drive through [`DaemonHandle`].
pub struct Pipeline {
    pub handle: DaemonHandle,
    pub(super) threads: Vec<JoinHandle<()>>,
}

/// The next message, beating `pulse` as idle every [`IDLE_BEAT`] while none comes (waiting
/// is not a hang); `None` once the sender is gone.
fn recv_beating<T>(rx: &Receiver<T>, pulse: &Pulse) -> Option<T> {
    loop {
        match rx.recv_timeout(IDLE_BEAT) {
            Ok(v) => return Some(v),
            Err(RecvTimeoutError::Timeout) => pulse.beat(None),
            Err(RecvTimeoutError::Disconnected) => return None,
        }
    }
}

/// The lift check, asked of the inference thread (it owns the camera and the model, and
/// waits on this very grasp while the arm moves).
struct LookRequest {
    object: String,
    first: FirstLook,
    reply: Sender<Result<LiftLook, String>>,
}

/// The arm thread's side of the lift check: the look, asked of the inference thread.
fn ask_for_look(tx: &Sender<LookRequest>, object: &str, first: &FirstLook) -> Result<LiftLook, String> {
    let (reply, answer) = bounded(1);
    tx.send(LookRequest { object: object.to_string(), first: *first, reply })
        .map_err(|_| "the inference thread is gone".to_string())?;
    match answer.recv_timeout(LIFT_LOOK_TIMEOUT) {
        Ok(look) => look,
        Err(_) => Err(format!("no second look within {} s", LIFT_LOOK_TIMEOUT.as_secs())),
    }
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
        let (look_tx, look_rx) = bounded::<LookRequest>(1);
        let (lift_m, min_iou) = (arm_settings.lift_check_m, arm_settings.lift_check_min_iou);

        let s = shared.clone();
        let inference = std::thread::Builder::new()
            .name("graspd-infer".into())
            .spawn(move || {
                while let Some(job) = recv_beating(&jobs_rx, &s.infer_pulse) {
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
                                // thread's own pulse covers the motion): keep beating, and
                                // answer the lift check's second look when it comes.
                                let missed = loop {
                                    crossbeam_channel::select! {
                                        recv(done_rx) -> m => break m.ok().flatten(),
                                        recv(look_rx) -> req => if let Ok(req) = req {
                                            s.infer_pulse.beat(Some("lift check"));
                                            let look = perception.look_again(&req.object, &req.first, lift_m, min_iou);
                                            let _ = req.reply.send(look);
                                            s.infer_pulse.beat(None);
                                        },
                                        default(IDLE_BEAT) => s.infer_pulse.beat(None),
                                    }
                                };
                                if let Some(missed) = missed {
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
                while let Some(mut job) = recv_beating(&arm_rx, &s.arm_pulse) {
                    s.arm_pulse.beat(Some("a grasp sequence"));
                    // Re-arm the motion link for this command, unless a stop has
                    // already cancelled it (stop sets both under the state lock).
                    if let Some(i) = &s.interrupt {
                        let _st = lock(&s);
                        if !job.cancel.load(Ordering::SeqCst) {
                            i.clear();
                        }
                    }
                    let mut check = LiftCheck::for_command(&job.rec, job.target, &arm_settings, |object, first| {
                        ask_for_look(&look_tx, object, first)
                    });
                    let held_check = check.as_mut().map(|c| c as &mut dyn HeldCheck);
                    pipeline::execute(&mut *motion, &job.target, &arm_settings, &job.cancel, &mut job.rec, held_check);
                    job.rec.lift_check = check.and_then(|c| c.look);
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
