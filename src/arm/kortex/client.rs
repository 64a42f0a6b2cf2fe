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

use std::collections::HashMap;
use std::io::Write;
use std::net::{Shutdown, SocketAddr, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, AtomicU16, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use crossbeam_channel::{bounded, unbounded, Receiver, RecvTimeoutError, Sender};
use prost::Message;
use thiserror::Error;

use super::codec::{read_frame, CodecError, FrameType, KortexFrame};
use super::proto::{base, common, session, ErrorCodes, ErrorMsg, SubErrorCodes};
use super::uids;
use crate::arm::Interrupt;

/// Idle time after which a KeepAlive is sent (the official client's 150 ms).
pub const KEEP_ALIVE_IDLE: Duration = Duration::from_millis(150);
/// KeepAlive call timeout: 0.8 × the idle period, as the official client.
const KEEP_ALIVE_TIMEOUT: Duration = Duration::from_millis(120);
const KEEP_ALIVE_TICK: Duration = Duration::from_millis(10);
const CLOSE_SESSION_TIMEOUT: Duration = Duration::from_millis(1000);
/// Waits look at the interrupt this often.
const WAIT_SLICE: Duration = Duration::from_millis(5);
/// How long Stop waits for its reply once the interrupt is raised: the stop
/// session has already sent its own Stop, this one is a second try.
const INTERRUPTED_STOP_TIMEOUT: Duration = Duration::from_millis(300);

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

#[derive(Debug, Error)]
pub enum KortexError {
    #[error("cannot resolve arm address {addr}: {reason}")]
    Resolve { addr: String, reason: String },
    #[error("cannot connect to the arm at {addr} within {timeout_ms} ms: {source}")]
    Connect {
        addr: String,
        timeout_ms: u128,
        #[source]
        source: std::io::Error,
    },
    #[error("{call} refused by the arm: {code_name} ({code}) / {sub_name} ({sub_code}): {text}")]
    Server { call: &'static str, code: u32, code_name: String, sub_code: u32, sub_name: String, text: String },
    #[error("{call}: no reply within {timeout_ms} ms")]
    Timeout { call: &'static str, timeout_ms: u128 },
    #[error("{call}: connection to the arm lost ({reason}); the command was not re-sent")]
    ConnectionLost { call: &'static str, reason: String },
    #[error("{call}: could not send the request: {source}")]
    Send {
        call: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("{call}: reply is not a valid {expected}: {source}")]
    BadReply {
        call: &'static str,
        expected: &'static str,
        #[source]
        source: prost::DecodeError,
    },
    #[error("frame encoding failed: {0}")]
    Codec(#[from] CodecError),
    #[error("all 65536 message ids are waiting for replies")]
    NoFreeMessageId,
    #[error("the client was closed")]
    Closed,
    #[error("no {kind} action named {name:?} on the arm (found: {available:?})")]
    ActionNotFound { name: String, kind: &'static str, available: Vec<String> },
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    #[error("notification subscription {handle} was ended by Unsubscribe")]
    SubscriptionEnded { handle: u32 },
    #[error("{call}: interrupted by stop")]
    Interrupted { call: &'static str },
}

impl KortexError {
    /// Builds a typed server error from an error response (§2.5): codes from
    /// the `Error` payload, falling back to the header fields.
    fn from_error_frame(call: &'static str, f: &KortexFrame) -> Self {
        let (code, sub_code, text) = match ErrorMsg::decode(&f.payload[..]) {
            Ok(e) if e.error_code != 0 => (e.error_code as u32, e.error_sub_code, e.error_sub_string),
            _ => (
                u32::from(f.frame_info.error_code),
                u32::from(f.frame_info.sub_error_code),
                "error details were not received from the arm".to_owned(),
            ),
        };
        Self::Server {
            call,
            code,
            code_name: error_code_name(code),
            sub_code,
            sub_name: sub_error_name(sub_code),
            text,
        }
    }

    /// True if this is a server error with the given sub-code.
    pub fn is_sub_code(&self, sub: SubErrorCodes) -> bool {
        matches!(self, Self::Server { sub_code, .. } if *sub_code == sub as u32)
    }
}

pub fn error_code_name(code: u32) -> String {
    ErrorCodes::try_from(code as i32).map(|c| c.as_str_name().to_owned()).unwrap_or_else(|_| format!("ERROR_{code}"))
}

pub fn sub_error_name(code: u32) -> String {
    SubErrorCodes::try_from(code as i32)
        .map(|c| c.as_str_name().to_owned())
        .unwrap_or_else(|_| format!("SUB_ERROR_{code}"))
}

/// Reply routes of one connection. `alive` is flipped under the same lock
/// that guards the maps, so a waiter registered after the connection died is
/// refused instead of waiting forever.
struct Routes {
    alive: bool,
    dead_reason: String,
    next_id: u16,
    pending: HashMap<u16, Sender<KortexFrame>>,
    action_subs: HashMap<u16, Sender<base::ActionNotification>>,
}

struct Connection {
    generation: u64,
    interrupt: Interrupt,
    /// The client's count of motion frames written to the arm (all connections).
    motion_sent: Arc<AtomicU64>,
    writer: Mutex<TcpStream>,
    session_id: AtomicU16,
    routes: Mutex<Routes>,
    last_sent: Mutex<Instant>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panicked holder cannot leave these maps inconsistent in a way that
    // matters more than losing the connection, so keep going.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Connection {
    /// A live connection with no session yet and nothing in flight.
    fn new(generation: u64, stream: TcpStream, interrupt: Interrupt, motion_sent: Arc<AtomicU64>) -> Connection {
        Connection {
            generation,
            interrupt,
            motion_sent,
            writer: Mutex::new(stream),
            session_id: AtomicU16::new(0),
            routes: Mutex::new(Routes {
                alive: true,
                dead_reason: String::new(),
                next_id: 0,
                pending: HashMap::new(),
                action_subs: HashMap::new(),
            }),
            last_sent: Mutex::new(Instant::now()),
        }
    }

    fn is_alive(&self) -> bool {
        lock(&self.routes).alive
    }

    fn session(&self) -> u16 {
        self.session_id.load(Ordering::SeqCst)
    }

    /// Marks the connection dead and wakes every waiter and subscriber.
    fn kill(&self, reason: &str) {
        self.end(reason, true);
    }

    /// Ends the connection; `lost` says whether that is a fault (logged as a
    /// warning) or our own close (not a loss, logged at debug).
    fn end(&self, reason: &str, lost: bool) {
        {
            let mut r = lock(&self.routes);
            if r.alive {
                r.alive = false;
                r.dead_reason = reason.to_owned();
                if lost {
                    log::warn!("Kortex connection {} lost: {reason}", self.generation);
                } else {
                    log::debug!("Kortex connection {} closed: {reason}", self.generation);
                }
            }
            r.pending.clear();
            r.action_subs.clear();
        }
        let _ = lock(&self.writer).shutdown(Shutdown::Both);
    }

    fn dead_reason(&self) -> String {
        lock(&self.routes).dead_reason.clone()
    }

    /// Picks the next free message id (wrapping, skipping ids in flight).
    fn register(&self, call: &'static str, tx: Sender<KortexFrame>) -> Result<u16, KortexError> {
        let mut r = lock(&self.routes);
        if !r.alive {
            return Err(KortexError::ConnectionLost { call, reason: r.dead_reason.clone() });
        }
        for _ in 0..=u16::MAX as u32 {
            r.next_id = r.next_id.wrapping_add(1);
            let id = r.next_id;
            if let std::collections::hash_map::Entry::Vacant(e) = r.pending.entry(id) {
                e.insert(tx);
                return Ok(id);
            }
        }
        Err(KortexError::NoFreeMessageId)
    }

    fn unregister(&self, id: u16) {
        lock(&self.routes).pending.remove(&id);
    }

    /// Sends one request and waits for its reply payload. Once the interrupt is
    /// raised, calls other than Stop and the session's own upkeep are refused
    /// unsent, and a wait in progress ends at once.
    fn call(&self, uid: u32, payload: Vec<u8>, timeout: Duration) -> Result<Vec<u8>, KortexError> {
        let name = uids::uid_name(uid);
        let interruptible =
            !matches!(uid, uids::STOP | uids::APPLY_EMERGENCY_STOP | uids::CLOSE_SESSION | uids::KEEP_ALIVE);
        if interruptible && self.interrupt.is_raised() {
            return Err(KortexError::Interrupted { call: name });
        }
        let (tx, rx) = bounded(1);
        let id = self.register(name, tx)?;
        let frame = KortexFrame::request(self.session(), id, uid, payload);
        let bytes = match frame.encode() {
            Ok(b) => b,
            Err(e) => {
                self.unregister(id);
                return Err(e.into());
            }
        };
        {
            let mut w = lock(&self.writer);
            if let Err(e) = w.write_all(&bytes) {
                drop(w);
                self.unregister(id);
                self.kill(&format!("write failed: {e}"));
                return Err(KortexError::Send { call: name, source: e });
            }
            *lock(&self.last_sent) = Instant::now();
            if uids::is_motion_uid(uid) {
                self.motion_sent.fetch_add(1, Ordering::SeqCst);
            }
        }
        log::trace!("sent {name} (msg {id}, session {})", frame.message_info.session_id);
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match rx.recv_timeout(left.min(WAIT_SLICE)) {
                Ok(resp) if resp.is_error() => return Err(KortexError::from_error_frame(name, &resp)),
                Ok(resp) => return Ok(resp.payload),
                Err(RecvTimeoutError::Timeout) if interruptible && self.interrupt.is_raised() => {
                    self.unregister(id);
                    return Err(KortexError::Interrupted { call: name });
                }
                Err(RecvTimeoutError::Timeout) if left.is_zero() => {
                    self.unregister(id);
                    return Err(KortexError::Timeout { call: name, timeout_ms: timeout.as_millis() });
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => {
                    return Err(KortexError::ConnectionLost { call: name, reason: self.dead_reason() })
                }
            }
        }
    }

    /// Routes one received frame. Never panics, whatever the frame holds.
    fn dispatch(&self, frame: KortexFrame) {
        match frame.frame_type() {
            Some(FrameType::Response) => {
                // The official client adopts the session id of every response.
                let sid = frame.message_info.session_id;
                if sid != 0 {
                    self.session_id.store(sid, Ordering::SeqCst);
                }
                let id = frame.message_info.message_id;
                let waiter = lock(&self.routes).pending.remove(&id);
                match waiter {
                    Some(tx) => {
                        let _ = tx.send(frame);
                    }
                    None => log::warn!("reply to unknown message id {id} ({}) dropped", uids::uid_name(frame.uid())),
                }
            }
            Some(FrameType::Notification) => {
                let handle = frame.message_info.message_id;
                if frame.service_info.service_id() != uids::SERVICE_BASE {
                    log::debug!("notification from service {} ignored", frame.service_info.service_id());
                    return;
                }
                let tx = lock(&self.routes).action_subs.get(&handle).cloned();
                let Some(tx) = tx else {
                    log::debug!("notification for unknown handle {handle} ignored");
                    return;
                };
                match base::ActionNotification::decode(&frame.payload[..]) {
                    Ok(n) => {
                        let _ = tx.send(n);
                    }
                    Err(e) => log::warn!("undecodable ActionNotification on handle {handle}: {e}"),
                }
            }
            other => log::warn!("unsupported frame type {other:?} ({}) dropped", frame.frame_info.frame_type),
        }
    }
}

/// A live ActionTopic subscription on one connection.
pub struct ActionSubscription {
    handle: u32,
    generation: u64,
    rx: Receiver<base::ActionNotification>,
    conn: Arc<Connection>,
}

impl ActionSubscription {
    pub fn handle(&self) -> u32 {
        self.handle
    }

    /// Next notification, or `ConnectionLost` if the connection died, `Timeout`,
    /// or `Interrupted` as soon as the client's interrupt is raised.
    pub fn recv_timeout(&self, timeout: Duration) -> Result<base::ActionNotification, KortexError> {
        let deadline = Instant::now() + timeout;
        let got = loop {
            if self.conn.interrupt.is_raised() {
                return Err(KortexError::Interrupted { call: "ActionTopic notification" });
            }
            let left = deadline.saturating_duration_since(Instant::now());
            match self.rx.recv_timeout(left.min(WAIT_SLICE)) {
                Err(RecvTimeoutError::Timeout) if !left.is_zero() => continue,
                other => break other,
            }
        };
        match got {
            Ok(n) => Ok(n),
            Err(RecvTimeoutError::Timeout) => {
                Err(KortexError::Timeout { call: "ActionTopic notification", timeout_ms: timeout.as_millis() })
            }
            Err(RecvTimeoutError::Disconnected) if self.conn.is_alive() => {
                Err(KortexError::SubscriptionEnded { handle: self.handle })
            }
            Err(RecvTimeoutError::Disconnected) => {
                Err(KortexError::ConnectionLost { call: "ActionTopic notification", reason: self.conn.dead_reason() })
            }
        }
    }
}

struct ClientInner {
    cfg: KortexConfig,
    conn: Mutex<Option<Arc<Connection>>>,
    interrupt: Interrupt,
    motion_sent: Arc<AtomicU64>,
    /// Generation of the connection a motion sequence runs on: while set, a lost
    /// connection is not replaced (except to send Stop).
    pinned: Mutex<Option<u64>>,
    generation: AtomicU64,
    closed: AtomicBool,
    threads: Mutex<Vec<JoinHandle<()>>>,
}

/// Kortex client for one arm. All methods take `&self` and may be called from several threads.
pub struct KortexClient {
    inner: Arc<ClientInner>,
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
    fn connection_for(&self, uid: u32) -> Result<Arc<Connection>, KortexError> {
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

    fn call<M: Message + Default>(
        &self,
        uid: u32,
        input: &impl Message,
        expected: &'static str,
    ) -> Result<M, KortexError> {
        let reply = self.call_raw(uid, input.encode_to_vec(), self.inner.cfg.call_timeout)?;
        M::decode(&reply[..]).map_err(|source| KortexError::BadReply { call: uids::uid_name(uid), expected, source })
    }

    fn call_empty(&self, uid: u32, input: &impl Message) -> Result<(), KortexError> {
        self.call_raw(uid, input.encode_to_vec(), self.inner.cfg.call_timeout).map(|_| ())
    }

    /// Subscribes to ActionTopic (empty NotificationOptions, as the examples).
    pub fn subscribe_action_topic(&self) -> Result<ActionSubscription, KortexError> {
        let conn = self.connection_for(uids::ON_NOTIFICATION_ACTION_TOPIC)?;
        let reply = conn.call(
            uids::ON_NOTIFICATION_ACTION_TOPIC,
            common::NotificationOptions::default().encode_to_vec(),
            self.inner.cfg.call_timeout,
        )?;
        let handle = common::NotificationHandle::decode(&reply[..]).map_err(|source| KortexError::BadReply {
            call: "OnNotificationActionTopic",
            expected: "NotificationHandle",
            source,
        })?;
        let (tx, rx) = unbounded();
        {
            let mut r = lock(&conn.routes);
            // Notifications carry the handle in 16 bits (§6.1).
            if r.alive {
                r.action_subs.insert(handle.identifier as u16, tx);
            }
        }
        Ok(ActionSubscription { handle: handle.identifier, generation: conn.generation, rx, conn })
    }

    /// Ends a subscription. A subscription of a connection that has since
    /// died is already gone on the arm's side, so nothing is sent for it.
    pub fn unsubscribe(&self, sub: &ActionSubscription) -> Result<(), KortexError> {
        lock(&sub.conn.routes).action_subs.remove(&(sub.handle as u16));
        let current = lock(&self.inner.conn).clone();
        match current {
            Some(c) if c.generation == sub.generation && c.is_alive() => c
                .call(
                    uids::UNSUBSCRIBE,
                    common::NotificationHandle { identifier: sub.handle }.encode_to_vec(),
                    self.inner.cfg.call_timeout,
                )
                .map(|_| ()),
            _ => Ok(()),
        }
    }

    /// ExecuteAction: the reply comes as soon as the arm accepts the action.
    pub fn execute_action(&self, action: &base::Action) -> Result<(), KortexError> {
        self.call_empty(uids::EXECUTE_ACTION, action)
    }

    /// Ad-hoc reach_pose action with a Cartesian speed constraint.
    pub fn reach_pose(&self, target: &base::Pose, speed: Option<base::CartesianSpeed>) -> Result<(), KortexError> {
        self.execute_action(&reach_pose_action(target, speed))
    }

    pub fn read_all_actions(&self, action_type: base::ActionType) -> Result<Vec<base::Action>, KortexError> {
        let list: base::ActionList = self.call(
            uids::READ_ALL_ACTIONS,
            &base::RequestedActionType { action_type: action_type as i32 },
            "ActionList",
        )?;
        Ok(list.action_list)
    }

    /// Looks up a stored REACH_JOINT_ANGLES action by name (the examples' way to find "Home").
    pub fn find_joint_action(&self, name: &str) -> Result<base::ActionHandle, KortexError> {
        let actions = self.read_all_actions(base::ActionType::ReachJointAngles)?;
        match actions.iter().find(|a| a.name == name).and_then(|a| a.handle) {
            Some(h) => Ok(h),
            None => Err(KortexError::ActionNotFound {
                name: name.to_owned(),
                kind: "REACH_JOINT_ANGLES",
                available: actions.into_iter().map(|a| a.name).collect(),
            }),
        }
    }

    pub fn execute_action_from_reference(&self, handle: &base::ActionHandle) -> Result<(), KortexError> {
        self.call_empty(uids::EXECUTE_ACTION_FROM_REFERENCE, handle)
    }

    /// Gripper position command, 0 = open … 1 = closed, finger 1 (as the examples).
    pub fn send_gripper_position(&self, position: f64) -> Result<(), KortexError> {
        if !position.is_finite() || !(0.0..=1.0).contains(&position) {
            return Err(KortexError::InvalidArgument(format!("gripper position {position} is outside 0..1")));
        }
        let cmd = base::GripperCommand {
            mode: base::GripperMode::GripperPosition as i32,
            gripper: Some(base::Gripper {
                finger: vec![base::Finger { finger_identifier: 1, value: position as f32 }],
            }),
            duration: 0,
        };
        self.call_empty(uids::SEND_GRIPPER_COMMAND, &cmd)
    }

    pub fn get_measured_cartesian_pose(&self) -> Result<base::Pose, KortexError> {
        self.call(uids::GET_MEASURED_CARTESIAN_POSE, &common::Empty {}, "Pose")
    }

    /// Measured finger position (0..1) in position mode; `None` if no finger is reported.
    pub fn get_measured_gripper_position(&self) -> Result<Option<f32>, KortexError> {
        let g: base::Gripper = self.call(
            uids::GET_MEASURED_GRIPPER_MOVEMENT,
            &base::GripperRequest { mode: base::GripperMode::GripperPosition as i32 },
            "Gripper",
        )?;
        Ok(g.finger.first().map(|f| f.value))
    }

    pub fn get_arm_state(&self) -> Result<base::ArmStateInformation, KortexError> {
        self.call(uids::GET_ARM_STATE, &common::Empty {}, "ArmStateInformation")
    }

    pub fn stop(&self) -> Result<(), KortexError> {
        self.call_empty(uids::STOP, &common::Empty {})
    }

    /// Stop, waiting at most `timeout` for the arm's reply (the frame is on the
    /// wire either way, unless the link is down and cannot be reopened).
    pub fn stop_within(&self, timeout: Duration) -> Result<(), KortexError> {
        self.call_raw(uids::STOP, Vec::new(), timeout).map(|_| ())
    }

    pub fn apply_emergency_stop(&self) -> Result<(), KortexError> {
        self.call_empty(uids::APPLY_EMERGENCY_STOP, &common::Empty {})
    }

    pub fn clear_faults(&self) -> Result<(), KortexError> {
        self.call_empty(uids::CLEAR_FAULTS, &common::Empty {})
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

/// The ad-hoc Action for ExecuteAction(reach_pose).
pub fn reach_pose_action(target: &base::Pose, speed: Option<base::CartesianSpeed>) -> base::Action {
    base::Action {
        name: "graspd reach_pose".into(),
        action_parameters: Some(base::action::ActionParameters::ReachPose(base::ConstrainedPose {
            target_pose: Some(*target),
            constraint: speed.map(|s| base::CartesianTrajectoryConstraint {
                r#type: Some(base::cartesian_trajectory_constraint::Type::Speed(s)),
            }),
        })),
        ..Default::default()
    }
}

fn reader_loop(mut stream: TcpStream, conn: &Connection) {
    loop {
        match read_frame(&mut stream) {
            Ok(frame) => conn.dispatch(frame),
            Err(e) => {
                // Any framing error means the stream is out of sync: drop it.
                conn.kill(&e.to_string());
                return;
            }
        }
    }
}

fn keep_alive_loop(conn: &Connection) {
    while conn.is_alive() {
        thread::sleep(KEEP_ALIVE_TICK);
        let idle = lock(&conn.last_sent).elapsed();
        if idle >= KEEP_ALIVE_IDLE {
            // A timed-out KeepAlive is ignored, as in the official client.
            if let Err(e) = conn.call(uids::KEEP_ALIVE, Vec::new(), KEEP_ALIVE_TIMEOUT) {
                log::debug!("KeepAlive: {e}");
                // Avoid a tight loop when the arm is slow to answer.
                *lock(&conn.last_sent) = Instant::now();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::TcpListener;

    fn test_conn() -> (Connection, TcpStream) {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let a = TcpStream::connect(l.local_addr().unwrap()).unwrap();
        let (b, _) = l.accept().unwrap();
        let conn = Connection::new(1, a, Interrupt::default(), Arc::default());
        (conn, b)
    }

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

    #[test]
    fn message_ids_wrap_and_skip_ids_in_flight() {
        let (conn, _peer) = test_conn();
        lock(&conn.routes).next_id = u16::MAX - 1;
        let (tx, _rx) = bounded(1);
        assert_eq!(conn.register("x", tx.clone()).unwrap(), u16::MAX);
        assert_eq!(conn.register("x", tx.clone()).unwrap(), 0);
        // id 1 is in flight: the next free one is 2.
        lock(&conn.routes).pending.insert(1, tx.clone());
        assert_eq!(conn.register("x", tx).unwrap(), 2);
    }

    #[test]
    fn dispatch_routes_responses_and_adopts_the_session() {
        let (conn, _peer) = test_conn();
        let (tx, rx) = bounded(1);
        let id = conn.register("x", tx).unwrap();
        let req = KortexFrame::request(0, id, uids::CREATE_SESSION, vec![]);
        conn.dispatch(KortexFrame::response_to(&req, 0x42, vec![]));
        assert_eq!(rx.try_recv().unwrap().message_info.message_id, id);
        assert_eq!(conn.session(), 0x42);
    }

    #[test]
    fn dispatch_routes_action_notifications_by_handle() {
        let (conn, _peer) = test_conn();
        let (tx, rx) = unbounded();
        lock(&conn.routes).action_subs.insert(3, tx);
        let n = base::ActionNotification { action_event: base::ActionEvent::ActionEnd as i32, ..Default::default() };
        conn.dispatch(KortexFrame::notification(7, 3, uids::ON_NOTIFICATION_ACTION_TOPIC, n.encode_to_vec()));
        conn.dispatch(KortexFrame::notification(7, 9, uids::ON_NOTIFICATION_ACTION_TOPIC, n.encode_to_vec()));
        assert_eq!(rx.try_recv().unwrap(), n);
        assert!(rx.try_recv().is_err(), "handle 9 is not ours");
    }

    #[test]
    fn error_frames_become_typed_server_errors() {
        let req = KortexFrame::request(7, 3, uids::EXECUTE_ACTION, vec![]);
        let f = KortexFrame::error_response_to(&req, 7, 3, 22, "robot in fault");
        match KortexError::from_error_frame("ExecuteAction", &f) {
            KortexError::Server { code, code_name, sub_code, sub_name, text, .. } => {
                assert_eq!((code, sub_code), (3, 22));
                assert_eq!(code_name, "ERROR_DEVICE");
                assert_eq!(sub_name, "ROBOT_IN_FAULT");
                assert_eq!(text, "robot in fault");
            }
            other => panic!("unexpected {other:?}"),
        }
        // Header-only error (no Error payload): fall back to the header fields.
        let mut bare = KortexFrame::response_to(&req, 7, vec![]);
        bare.frame_info.error_code = 1;
        bare.frame_info.sub_error_code = 5;
        assert!(KortexError::from_error_frame("X", &bare).is_sub_code(SubErrorCodes::UnsupportedMethod));
    }

    /// Bounded property test: arbitrary frames never panic the dispatcher.
    #[test]
    fn dispatcher_never_panics_on_arbitrary_frames() {
        let (conn, _peer) = test_conn();
        let (tx, _rx) = unbounded();
        lock(&conn.routes).action_subs.insert(1, tx);
        let mut seed: u64 = 0xDEAD_BEEF_1234_5678;
        let mut next = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        for _ in 0..20_000 {
            let mut f = KortexFrame::request(0, 0, 0, vec![]);
            f.frame_info = super::super::codec::FrameInfo::from_word(next() as u32);
            f.message_info = super::super::codec::MessageInfo::from_word((next() as u32) & 0xFFFF_0003);
            f.service_info = super::super::codec::ServiceInfo::from_word(next() as u32 & 0xF002_FFFF);
            f.payload = (0..next() % 24).map(|_| next() as u8).collect();
            conn.dispatch(f);
        }
    }
}
