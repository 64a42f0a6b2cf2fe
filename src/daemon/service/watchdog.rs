//! Supervision for systemd's watchdog: [`Pipeline::check_alive`] reads the worker threads'
//! pulses, [`Pipeline::supervise`] pings `WATCHDOG=1` while they respond, and the start-up
//! pings keep the watchdog fed while the stages are built and the model warms up.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::worker::Pipeline;
use crate::daemon::liveness::{Liveness, Unresponsive};
use crate::daemon::notify::Notifier;

impl Pipeline {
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
}

/// Pings systemd's watchdog while start-up runs (loading a model can take longer
/// than the watchdog timeout; TimeoutStartSec= bounds start-up itself). Stops when dropped.
pub(super) struct StartupPings(Option<(Arc<AtomicBool>, JoinHandle<()>)>);

impl Drop for StartupPings {
    fn drop(&mut self) {
        if let Some((done, t)) = self.0.take() {
            done.store(true, Ordering::SeqCst);
            let _ = t.join();
        }
    }
}

pub(super) fn ping_while_starting(notifier: &Arc<Notifier>) -> StartupPings {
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
