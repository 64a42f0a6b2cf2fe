//! [`KortexClient`]: the live connection or a fresh one with a new session, the motion
//! sequence's pinned connection, raw calls and the one retry an idempotent call gets,
//! and closing.

use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::{self, JoinHandle};
use std::time::Duration;

use prost::Message;

use super::connection::{keep_alive_loop, reader_loop, Connection};
use super::{lock, KortexConfig, KortexError};
use crate::arm::kortex::proto::session;
use crate::arm::kortex::uids;
use crate::arm::Interrupt;

const CLOSE_SESSION_TIMEOUT: Duration = Duration::from_millis(1000);

/// How long Stop waits for its reply once the interrupt is raised: the stop
/// session has already sent its own Stop, this one is a second try.
const INTERRUPTED_STOP_TIMEOUT: Duration = Duration::from_millis(300);

pub(super) struct ClientInner {
    pub(super) cfg: KortexConfig,
    pub(super) conn: Mutex<Option<Arc<Connection>>>,
    pub(super) interrupt: Interrupt,
    pub(super) motion_sent: Arc<AtomicU64>,
    /// Generation of the connection a motion sequence runs on: while set, a lost
    /// connection is not replaced (except to send Stop).
    pub(super) pinned: Mutex<Option<u64>>,
    pub(super) generation: AtomicU64,
    pub(super) closed: AtomicBool,
    pub(super) threads: Mutex<Vec<JoinHandle<()>>>,
}

/// Kortex client for one arm. All methods take `&self` and may be called from several threads.
pub struct KortexClient {
    pub(super) inner: Arc<ClientInner>,
}

impl KortexClient {
    /// Connects and opens a session right away, so bad addresses and
    /// credentials are reported at start-up.
    pub fn connect(cfg: KortexConfig) -> Result<Self, KortexError> {
        let client = Self {
            inner: Arc::new(ClientInner {
                cfg,
                conn: Mutex::new(None),
                interrupt: Interrupt::default(),
                motion_sent: Arc::new(AtomicU64::new(0)),
                pinned: Mutex::new(None),
                generation: AtomicU64::new(0),
                closed: AtomicBool::new(false),
                threads: Mutex::new(Vec::new()),
            }),
        };
        client.connection()?;
        Ok(client)
    }

    pub fn config(&self) -> &KortexConfig {
        &self.inner.cfg
    }

    /// Session id of the current connection, `None` if it is down.
    pub fn session_id(&self) -> Option<u16> {
        lock(&self.inner.conn).as_ref().filter(|c| c.is_alive()).map(|c| c.session())
    }

    /// How many connections (each with its own session) were opened so far.
    pub fn connections_opened(&self) -> u64 {
        self.inner.generation.load(Ordering::SeqCst)
    }

    /// Motion frames (ExecuteAction, gripper commands…) written to the arm so far:
    /// what the record may call "sent".
    pub fn motion_frames_sent(&self) -> u64 {
        self.inner.motion_sent.load(Ordering::SeqCst)
    }

    /// The handle that interrupts this client's waits from another thread.
    pub fn interrupt_handle(&self) -> Interrupt {
        self.inner.interrupt.clone()
    }

    /// Pins the current connection for a motion sequence (see [`crate::arm::ArmMotion::begin_sequence`]).
    /// A link that dropped between commands is reopened here, before the first step.
    pub fn begin_sequence(&self) {
        let current = match self.connection() {
            Ok(c) => Some(c.generation),
            Err(e) => {
                log::warn!("motion sequence: no arm connection: {e}");
                None
            }
        };
        // No connection: pin one that cannot exist, so the first step fails with the reason.
        *lock(&self.inner.pinned) = Some(current.unwrap_or(u64::MAX));
    }

    pub fn end_sequence(&self) {
        *lock(&self.inner.pinned) = None;
    }

    /// The live connection, or a fresh one with a new session. Inside a motion
    /// sequence only Stop (and emergency stop) may use or open another one.
    pub(super) fn connection_for(&self, uid: u32) -> Result<Arc<Connection>, KortexError> {
        if self.inner.closed.load(Ordering::SeqCst) {
            return Err(KortexError::Closed);
        }
        let stop = matches!(uid, uids::STOP | uids::APPLY_EMERGENCY_STOP);
        let pinned = *lock(&self.inner.pinned);
        let mut slot = lock(&self.inner.conn);
        if let Some(c) = slot.as_ref() {
            if c.is_alive() && (stop || pinned.is_none_or(|g| g == c.generation)) {
                return Ok(c.clone());
            }
        }
        if pinned.is_some() && !stop {
            return Err(KortexError::ConnectionLost {
                call: uids::uid_name(uid),
                reason: "the link dropped during the motion sequence, which does not go on on a new session".into(),
            });
        }
        if stop && self.inner.interrupt.is_raised() {
            // The stop session has sent Stop already; do not spend seconds reconnecting.
            return Err(KortexError::Interrupted { call: uids::uid_name(uid) });
        }
        if let Some(c) = slot.as_ref().filter(|c| !c.is_alive()) {
            log::info!("Kortex connection {} is down; reconnecting with a new session", c.generation);
        }
        let conn = self.open()?;
        *slot = Some(conn.clone());
        Ok(conn)
    }

    /// The live connection, or a fresh one (outside a motion sequence).
    fn connection(&self) -> Result<Arc<Connection>, KortexError> {
        self.connection_for(0)
    }

    fn open(&self) -> Result<Arc<Connection>, KortexError> {
        let cfg = &self.inner.cfg;
        let addr_text = format!("{}:{}", cfg.host, cfg.port);
        let addrs: Vec<SocketAddr> = addr_text
            .to_socket_addrs()
            .map_err(|e| KortexError::Resolve { addr: addr_text.clone(), reason: e.to_string() })?
            .collect();
        let mut last_err = None;
        let mut stream = None;
        for a in &addrs {
            match TcpStream::connect_timeout(a, cfg.connect_timeout) {
                Ok(s) => {
                    stream = Some(s);
                    break;
                }
                Err(e) => last_err = Some(e),
            }
        }
        let stream = match stream {
            Some(s) => s,
            None => {
                let source = last_err.unwrap_or_else(|| std::io::Error::other("address resolved to nothing"));
                return Err(KortexError::Connect {
                    addr: addr_text,
                    timeout_ms: cfg.connect_timeout.as_millis(),
                    source,
                });
            }
        };
        let io_err = |source| KortexError::Connect {
            addr: addr_text.clone(),
            timeout_ms: cfg.connect_timeout.as_millis(),
            source,
        };
        stream.set_nodelay(true).map_err(io_err)?;
        stream.set_write_timeout(Some(cfg.call_timeout)).map_err(io_err)?;
        let reader = stream.try_clone().map_err(io_err)?;
        let generation = self.inner.generation.fetch_add(1, Ordering::SeqCst) + 1;
        let conn =
            Arc::new(Connection::new(generation, stream, self.inner.interrupt.clone(), self.inner.motion_sent.clone()));
        let reader_thread = {
            let conn = conn.clone();
            thread::Builder::new()
                .name(format!("kortex-rx-{generation}"))
                .spawn(move || reader_loop(reader, &conn))
                .map_err(io_err)?
        };
        let info = session::CreateSessionInfo {
            username: cfg.username.clone(),
            session_inactivity_timeout: cfg.session_inactivity_timeout_ms,
            password: cfg.password.clone(),
            connection_inactivity_timeout: cfg.connection_inactivity_timeout_ms,
        };
        if let Err(e) = conn.call(uids::CREATE_SESSION, info.encode_to_vec(), cfg.call_timeout) {
            conn.kill("CreateSession failed");
            let _ = reader_thread.join();
            return Err(e);
        }
        log::info!("Kortex session {} open on {addr_text} (connection {generation})", conn.session());
        let ka_thread = {
            let conn = conn.clone();
            thread::Builder::new()
                .name(format!("kortex-ka-{generation}"))
                .spawn(move || keep_alive_loop(&conn))
                .map_err(io_err)?
        };
        let mut threads = lock(&self.inner.threads);
        threads.retain(|t| !t.is_finished());
        threads.push(reader_thread);
        threads.push(ka_thread);
        Ok(conn)
    }

    /// Raw call with an explicit timeout: returns the reply payload.
    ///
    /// If the connection turns out to be dead, an idempotent call (a read,
    /// Stop, ClearFaults…) is sent once more on a fresh session. A motion
    /// command never is: the caller gets `ConnectionLost` and decides.
    pub fn call_raw(&self, uid: u32, payload: Vec<u8>, timeout: Duration) -> Result<Vec<u8>, KortexError> {
        let retry = is_retry_safe(uid).then(|| payload.clone());
        let timeout = if uid == uids::STOP && self.inner.interrupt.is_raised() {
            timeout.min(INTERRUPTED_STOP_TIMEOUT)
        } else {
            timeout
        };
        match (self.connection_for(uid)?.call(uid, payload, timeout), retry) {
            (Err(e @ (KortexError::ConnectionLost { .. } | KortexError::Send { .. })), Some(payload)) => {
                log::info!("{}: {e}; retrying once on a new session", uids::uid_name(uid));
                self.connection_for(uid)?.call(uid, payload, timeout)
            }
            (result, _) => result,
        }
    }

    pub(super) fn call<M: Message + Default>(
        &self,
        uid: u32,
        input: &impl Message,
        expected: &'static str,
    ) -> Result<M, KortexError> {
        let reply = self.call_raw(uid, input.encode_to_vec(), self.inner.cfg.call_timeout)?;
        M::decode(&reply[..]).map_err(|source| KortexError::BadReply { call: uids::uid_name(uid), expected, source })
    }

    pub(super) fn call_empty(&self, uid: u32, input: &impl Message) -> Result<(), KortexError> {
        self.call_raw(uid, input.encode_to_vec(), self.inner.cfg.call_timeout).map(|_| ())
    }

    /// Sends CloseSession (1 s timeout, ignored like the official client) and
    /// closes the socket. Later calls fail with `Closed`.
    pub fn close(&self) {
        if self.inner.closed.swap(true, Ordering::SeqCst) {
            return;
        }
        if let Some(c) = lock(&self.inner.conn).take() {
            if c.is_alive() {
                if let Err(e) = c.call(uids::CLOSE_SESSION, Vec::new(), CLOSE_SESSION_TIMEOUT) {
                    log::debug!("CloseSession: {e}");
                }
            }
            c.end("client closed", false);
        }
        let threads: Vec<_> = lock(&self.inner.threads).drain(..).collect();
        for t in threads {
            let _ = t.join();
        }
    }
}

impl Drop for KortexClient {
    fn drop(&mut self) {
        self.close();
    }
}

/// Calls that may be re-sent after a lost connection: nothing that moves the
/// arm, and nothing tied to the old session.
fn is_retry_safe(uid: u32) -> bool {
    !uids::is_motion_uid(uid)
        && !matches!(
            uid,
            uids::CREATE_SESSION
                | uids::CLOSE_SESSION
                | uids::KEEP_ALIVE
                | uids::UNSUBSCRIBE
                | uids::ON_NOTIFICATION_ACTION_TOPIC
        )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_idempotent_calls_are_retried() {
        for uid in
            [uids::GET_ARM_STATE, uids::STOP, uids::CLEAR_FAULTS, uids::APPLY_EMERGENCY_STOP, uids::READ_ALL_ACTIONS]
        {
            assert!(is_retry_safe(uid), "{}", uids::uid_name(uid));
        }
        for uid in [
            uids::EXECUTE_ACTION,
            uids::EXECUTE_ACTION_FROM_REFERENCE,
            uids::SEND_GRIPPER_COMMAND,
            uids::CREATE_SESSION,
            uids::UNSUBSCRIBE,
        ] {
            assert!(!is_retry_safe(uid), "{}", uids::uid_name(uid));
        }
    }
}
