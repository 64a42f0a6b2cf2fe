//! Kortex TCP client: one session per TCP connection, request/response
//! matching by message id, ActionTopic notifications, keep-alive, and
//! reconnect with a fresh session. Plain threads and crossbeam channels.
//!
//! Threads per connection: a reader (dispatches responses to waiting callers
//! and notifications to subscribers) and a keep-alive ticker. Calls are made
//! from the caller's thread and block on a bounded(1) channel.
//!
//! Reconnect policy: a call that finds the connection dead opens a new one
//! (new TCP connection, new CreateSession) before sending. A call whose
//! connection dies while it waits fails with `ConnectionLost`; nothing is
//! ever re-sent, so a motion command is never replayed.
//!
//! - `connection`: one TCP connection: message ids, one call and its wait, the
//!   dispatch of what arrives, the reader and keep-alive threads;
//! - `sessions`: [`KortexClient`] itself: opening a connection with its session,
//!   reconnecting, pinning a motion sequence to one connection, the retry rule, close;
//! - `calls`: the Base calls graspd makes (actions, gripper, measured pose, stop…);
//! - `notifications`: ActionTopic subscriptions ([`ActionSubscription`]);
//! - `error`: [`KortexError`] and the names of the arm's error codes.
//!
//! This file: the connection parameters ([`KortexConfig`]).

mod calls;
mod connection;
mod error;
mod notifications;
mod sessions;

use std::sync::{Mutex, MutexGuard};
use std::time::Duration;

pub use calls::reach_pose_action;
pub use connection::KEEP_ALIVE_IDLE;
pub use error::{error_code_name, sub_error_name, KortexError};
pub use notifications::ActionSubscription;
pub use sessions::KortexClient;

/// Connection parameters. Credentials come from the caller; this module reads no files.
#[derive(Clone)]
pub struct KortexConfig {
    /// Host name or IP of the arm (the examples use 192.168.1.10).
    pub host: String,
    pub port: u16,
    pub username: String,
    pub password: String,
    pub connect_timeout: Duration,
    /// Default per-call timeout.
    pub call_timeout: Duration,
    /// Sent in CreateSession: the arm closes the session after this much inactivity.
    pub session_inactivity_timeout_ms: u32,
    /// Sent in CreateSession: the arm stops motion after this much inactivity.
    pub connection_inactivity_timeout_ms: u32,
}

impl std::fmt::Debug for KortexConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KortexConfig")
            .field("host", &self.host)
            .field("port", &self.port)
            .field("username", &self.username)
            .field("password", &"<redacted>")
            .field("connect_timeout", &self.connect_timeout)
            .field("call_timeout", &self.call_timeout)
            .field("session_inactivity_timeout_ms", &self.session_inactivity_timeout_ms)
            .field("connection_inactivity_timeout_ms", &self.connection_inactivity_timeout_ms)
            .finish()
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panicked holder cannot leave these maps inconsistent in a way that
    // matters more than losing the connection, so keep going.
    m.lock().unwrap_or_else(|p| p.into_inner())
}
