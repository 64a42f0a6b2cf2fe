//! Worker-thread heartbeats for systemd's watchdog: each worker beats a [`Pulse`]
//! while idle and at each job's start and end; `Pipeline::check_alive` reads them
//! against [`Liveness`] bounds.

use std::sync::Mutex;
use std::time::{Duration, Instant};

use crate::arm::ArmSettings;

/// How often an idle worker thread shows it still runs its loop.
pub const IDLE_BEAT: Duration = Duration::from_millis(200);

/// How long the arm thread waits for the lift check's second look (a frame and one query on
/// the slowest model this runs, the 3B-shaped package on a CPU) before putting the object back.
pub const LIFT_LOOK_TIMEOUT: Duration = Duration::from_secs(60);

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
    /// arm's own per-motion timeouts summed over the longest grasp sequence (a place pose
    /// and the lift check: seven motions, three gripper moves, and the check's wait for its
    /// second look), plus slack. Past these, the motion link's own timeouts have failed
    /// too, and a restart is what is left.
    pub fn for_arm(arm: &ArmSettings) -> Liveness {
        let look = if arm.lift_check_m > 0.0 { LIFT_LOOK_TIMEOUT.as_secs_f64() } else { 0.0 };
        let sequence = 7.0 * arm.move_timeout_s + 3.0 * arm.gripper_timeout_s + look;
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The arm's bound covers every timeout of the longest sequence, so a slow but healthy
    /// grasp is never called hung: with the lift check, its wait for the second look too.
    #[test]
    fn the_arm_bound_covers_the_longest_sequence_and_the_lift_checks_look() {
        let arm = ArmSettings::default();
        let plain = Liveness::for_arm(&arm).arm.as_secs_f64();
        assert_eq!(plain, 7.0 * 20.0 + 3.0 * 5.0 + 30.0);
        let checked = Liveness::for_arm(&ArmSettings { lift_check_m: 0.05, ..arm }).arm.as_secs_f64();
        assert_eq!(checked - plain, LIFT_LOOK_TIMEOUT.as_secs_f64());
    }
}
