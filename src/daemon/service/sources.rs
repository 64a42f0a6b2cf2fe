//! The command sources (the control socket, push-to-talk…): each a start function that
//! [`run`](super::run) calls with the daemon's handler, returning how to stop it.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use crate::command::{CommandHandler, CommandSettings};
use crate::daemon::DaemonError;

/// What a started command source leaves behind: called once, at shutdown, after the
/// pipeline has stopped the arm.
pub type StopSource = Box<dyn FnOnce() + Send>;

/// One input of commands (the control socket, push-to-talk…), started by [`run`](super::run) with the
/// daemon's handler once the pipeline threads run, before READY.
pub struct CommandSource {
    pub(super) start: StartSource,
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
