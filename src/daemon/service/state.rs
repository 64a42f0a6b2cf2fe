//! The state the command handle and the worker threads share: the queue, the running
//! command, the finished records kept for `wait`, the stop epoch, the links' stop
//! handles and the threads' pulses, behind one lock.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::Instant;

use crossbeam_channel::Sender;
use serde::Serialize;

use crate::arm::{ArmControl, Interrupt};
use crate::command::BusyPolicy;
use crate::daemon::liveness::Pulse;
use crate::daemon::notify::Notifier;
use crate::daemon::pipeline::GraspRecord;

/// Finished records kept for `wait` replies.
const KEEP_FINISHED: usize = 32;

/// A grasp command waiting in the job queue.
pub(super) struct Job {
    pub(super) id: u64,
    pub(super) object: String,
    /// The stop epoch when it was accepted: a stop since then cancels it.
    pub(super) epoch: u64,
}

/// The command the pipeline is working on (what `status` shows).
#[derive(Debug, Clone, Serialize)]
pub(super) struct Running {
    pub(super) id: u64,
    pub(super) object: String,
    pub(super) stage: &'static str,
    #[serde(skip)]
    pub(super) cancel: Arc<AtomicBool>,
}

/// The commands: queued, running, finished; behind [`Shared::state`].
#[derive(Default)]
pub(super) struct State {
    pub(super) next_id: u64,
    pub(super) running: Option<Running>,
    pub(super) queued: VecDeque<u64>,
    pub(super) last: Option<GraspRecord>,
    pub(super) finished: HashMap<u64, GraspRecord>,
    pub(super) order: VecDeque<u64>,
    /// The job queue's sending end; `None` once shutting down (which ends the
    /// inference loop, and with it the arm loop).
    pub(super) jobs: Option<Sender<Job>>,
}

/// What the command handle and the two worker threads share.
pub(super) struct Shared {
    pub(super) state: Mutex<State>,
    pub(super) changed: Condvar,
    pub(super) stop_epoch: AtomicU64,
    pub(super) policy: BusyPolicy,
    pub(super) dry_run: bool,
    /// The control link: a separate session used only for Stop (and capture-pose reads).
    pub(super) control: Option<Arc<dyn ArmControl>>,
    /// Interrupts the motion link's waits (live arm only).
    pub(super) interrupt: Option<Interrupt>,
    pub(super) out_dir: Option<std::path::PathBuf>,
    /// Heartbeats of the inference and the arm thread.
    pub(super) infer_pulse: Pulse,
    pub(super) arm_pulse: Pulse,
    /// Where state changes go as `STATUS=` lines (set by `graspd run`).
    pub(super) notifier: std::sync::OnceLock<Arc<Notifier>>,
}

/// The state, also after a worker panicked while holding it.
pub(super) fn lock(s: &Shared) -> MutexGuard<'_, State> {
    // A panicked worker must not take the stop path down with it.
    s.state.lock().unwrap_or_else(|p| p.into_inner())
}

impl Shared {
    /// Ends a command: its record becomes `last` and answers `wait`, and its
    /// files are (re)written now, with the final outcome.
    pub(super) fn finish(&self, mut rec: GraspRecord, started: Instant, working: Option<&image::RgbImage>) {
        rec.timings.total_ms = started.elapsed().as_secs_f64() * 1e3;
        log::info!("{}", rec.summary());
        if let Some(out) = &self.out_dir {
            if let Err(e) = crate::daemon::write_outputs(out, &rec, working) {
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
        // A remote model's server fault is the cell's state, not one command's: STATUS names it.
        let server = rec
            .reason
            .as_deref()
            .filter(|r| r.contains("model server "))
            .map(|r| format!(" ({r})"))
            .unwrap_or_default();
        let line = format!(
            "ready: #{} \"{}\" {}{server}, {queued} queued",
            rec.id,
            rec.object,
            format!("{:?}", rec.outcome).to_lowercase()
        );
        st.last = Some(rec);
        drop(st);
        self.changed.notify_all();
        self.report(|| line);
    }

    pub(super) fn set_stage(&self, id: u64, stage: &'static str) {
        if let Some(r) = lock(self).running.as_mut().filter(|r| r.id == id) {
            r.stage = stage;
        }
    }

    pub(super) fn report(&self, status: impl FnOnce() -> String) {
        if let Some(n) = self.notifier.get() {
            n.status(&status());
        }
    }
}
