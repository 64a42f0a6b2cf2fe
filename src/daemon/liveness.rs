//! Worker-thread heartbeats for systemd's watchdog: each worker beats a [`Pulse`]
//! while idle and at each job's start and end; `Pipeline::check_alive` reads them
//! against [`Liveness`] bounds.

use std::sync::Mutex;
use std::time::{Duration, Instant};

use crate::arm::ArmSettings;

/// How often an idle worker thread shows it still runs its loop.
pub const IDLE_BEAT: Duration = Duration::from_millis(200);

/// What a worker thread last showed of itself: when, and whether it was inside a job.
#[derive(Clone, Copy)]
pub(crate) struct Beat {
    pub(crate) at: Instant,
    pub(crate) busy: Option<&'static str>,
}

/// One worker thread's heartbeat, read by the watchdog check.
pub(crate) struct Pulse(Mutex<Beat>);

impl Pulse {
    pub(crate) fn new() -> Pulse {
        Pulse(Mutex::new(Beat { at: Instant::now(), busy: None }))
    }
    pub(crate) fn beat(&self, busy: Option<&'static str>) {
        *self.0.lock().unwrap_or_else(|p| p.into_inner()) = Beat { at: Instant::now(), busy };
    }
    pub(crate) fn read(&self) -> Beat {
        *self.0.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// How long a worker thread may go without a beat before the watchdog calls it hung.
#[derive(Debug, Clone, Copy)]
pub struct Liveness {
    /// Idle, it beats every [`IDLE_BEAT`]: a longer silence means its loop is stuck.
    pub idle: Duration,
    /// One perception (frame wait, model query, geometry).
    pub perception: Duration,
    /// One grasp sequence on the arm.
    pub arm: Duration,
}

impl Liveness {
    /// Bounds for the daemon: a perception well beyond any measured CPU query, and the
    /// arm's own per-motion timeouts summed over a grasp sequence (six motions, two
    /// gripper moves), plus slack. Past these, the motion link's own timeouts have
    /// failed too, and a restart is what is left.
    pub fn for_arm(arm: &ArmSettings) -> Liveness {
        let sequence = 6.0 * arm.move_timeout_s + 2.0 * arm.gripper_timeout_s;
        Liveness {
            idle: Duration::from_secs(5),
            perception: Duration::from_secs(120),
            arm: Duration::from_secs_f64(sequence + 30.0),
        }
    }
}

/// Why [`Pipeline::check_alive`] failed: systemd is not told the daemon works.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Unresponsive {
    #[error("the {thread} thread has exited")]
    Exited { thread: &'static str },
    #[error("the {thread} thread has been in {stage} for {secs:.1} s (limit {limit_s:.1} s)")]
    Stuck { thread: &'static str, stage: &'static str, secs: f64, limit_s: f64 },
    #[error("the idle {thread} thread has not run its loop for {secs:.1} s")]
    Silent { thread: &'static str, secs: f64 },
}
