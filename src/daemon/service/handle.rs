//! The command policy: [`DaemonHandle`] answers each request. A grasp is queued or, while
//! another runs, answered "busy" (`busy_policy`); `stop` never queues: it cancels the
//! running command, interrupts the motion link, drops the queue and sends Kortex Stop on
//! the control link; `status`, `last` and `wait` read the shared state.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::state::{lock, Job, Shared};
use crate::arm::{ArmError, KortexError};
use crate::command::{BusyPolicy, Command, CommandHandler, Request, Response};
use crate::daemon::pipeline::{GraspRecord, Outcome};

/// Grasp commands that may wait behind the running one (`busy_policy = "queue"`).
pub const QUEUE_CAPACITY: usize = 8;
/// How long `stop` waits for the arm to acknowledge Stop. The frame is on the
/// wire before this starts; a stalled arm must not hold up `stop` or shutdown.
pub const STOP_REPLY_TIMEOUT: Duration = Duration::from_millis(1000);

/// The running daemon's command entry point (a [`CommandHandler`]).
#[derive(Clone)]
pub struct DaemonHandle {
    pub(super) shared: Arc<Shared>,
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
