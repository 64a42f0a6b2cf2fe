//! The remote model's server, watched while the daemon serves: the STATUS line says when it stops
//! answering and when it is back, and the watch retries with backoff (0.5 s doubling to 30 s)
//! while it is down. Commands do not wait for the watch: each one dials the server itself, so the
//! first command after the server is back is served.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::daemon::notify::Notifier;
use crate::model::remote::{RemoteSettings, RemoteVcot};

const HEALTHY_POLL: Duration = Duration::from_secs(5);
const FIRST_RETRY: Duration = Duration::from_millis(500);
const LAST_RETRY: Duration = Duration::from_secs(30);

/// A running watch; dropping it ends the thread.
pub struct RemoteWatch {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl Drop for RemoteWatch {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Starts watching the server of `settings` (its own connection, not the pipeline's), reporting
/// each change of state to `notifier` (and the log). `up`: whether the server answered last
/// (the warm-up query's verdict), so that the first report is a change.
pub fn watch(settings: RemoteSettings, notifier: Arc<Notifier>, up: bool) -> RemoteWatch {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let thread = std::thread::Builder::new()
        .name("remote-watch".into())
        .spawn(move || {
            let mut probe = match RemoteVcot::new(settings) {
                Ok(p) => p,
                Err(e) => return log::warn!("not watching the model server: {e}"),
            };
            let (mut up, mut retry) = (up, FIRST_RETRY);
            while !flag.load(Ordering::SeqCst) {
                let wait = match probe.ping() {
                    Ok(()) => {
                        if !up {
                            let line = format!("ready: model server {} answers again", probe.server());
                            log::info!("{line}");
                            notifier.status(&line);
                        }
                        (up, retry) = (true, FIRST_RETRY);
                        HEALTHY_POLL
                    }
                    Err(e) => {
                        if up {
                            let line = format!("ready: {e}; commands are refused until it answers (retrying)");
                            log::warn!("{line}");
                            notifier.status(&line);
                        }
                        up = false;
                        let wait = retry;
                        retry = (retry * 2).min(LAST_RETRY);
                        wait
                    }
                };
                let until = Instant::now() + wait;
                while Instant::now() < until && !flag.load(Ordering::SeqCst) {
                    std::thread::sleep(Duration::from_millis(50));
                }
            }
        })
        .expect("spawning the remote-watch thread");
    RemoteWatch { stop, thread: Some(thread) }
}
