//! `FakeKortexServer`: a simulated Gen3 base that speaks the real Kortex wire
//! protocol on a loopback TCP port, for tests and `graspd fake-arm`.
//!
//! It assigns sessions, answers the calls graspd uses, simulates Cartesian
//! moves over time (the pose interpolates to the target at the requested
//! speed; ACTION_START then ACTION_END notifications), a gripper, the arm
//! state, and injected faults. Every frame it receives is recorded.

use std::collections::VecDeque;
use std::io::Write;
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU16, AtomicU32, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use prost::Message;
use thiserror::Error;

use super::codec::{read_frame_limited, FrameType, KortexFrame};
use super::proto::{base, common, session, ErrorCodes, SubErrorCodes};
use super::uids;

#[derive(Debug, Error)]
pub enum FakeError {
    #[error("the fake arm only listens on loopback addresses, not {0}")]
    NotLoopback(SocketAddr),
    #[error("fault {spec:?}: {reason}")]
    BadFault { spec: String, reason: String },
    #[error("listen address {addr:?} is not IP:PORT: {reason}")]
    BadAddress { addr: String, reason: String },
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: String,
        #[source]
        source: std::io::Error,
    },
}

/// Behaviour of the simulated arm.
#[derive(Debug, Clone)]
pub struct FakeArmConfig {
    pub username: String,
    pub password: String,
    /// Tool pose at start-up and after Home: metres / degrees (Kortex units).
    pub home_pose: base::Pose,
    /// Speed used when a reach_pose carries no speed constraint, m/s.
    pub default_speed_mps: f32,
    /// Multiplies every simulated duration (0.1 = ten times faster than real).
    pub time_scale: f64,
    /// Duration of the Home action before `time_scale`.
    pub home_duration: Duration,
    /// Gripper travel per second on the 0..1 scale.
    pub gripper_speed_per_s: f32,
    /// If set, closing stops at this position (an object between the fingers).
    pub gripper_object_at: Option<f32>,
    /// Open connections served at once; one more is closed as soon as it is accepted
    /// (each connection is a thread).
    pub max_connections: usize,
    /// The simulated cell (`graspd sim`): the gripper closes on the scene's objects and
    /// carries them, and a finger driven into an object or the table faults the arm.
    pub world: Option<Arc<Mutex<crate::sim::world::World>>>,
}

/// The longest frame the fake reads: graspd's requests are under a kilobyte, and a
/// hostile prefix may claim the protocol's 16 MB.
pub const FAKE_MAX_FRAME_LEN: usize = 1 << 20;

impl Default for FakeArmConfig {
    fn default() -> Self {
        Self {
            username: "admin".into(),
            password: "admin".into(),
            home_pose: base::Pose { x: 0.457, y: 0.0013, z: 0.434, theta_x: 90.0, theta_y: 0.0, theta_z: 90.0 },
            default_speed_mps: 0.1,
            time_scale: 1.0,
            home_duration: Duration::from_secs(3),
            gripper_speed_per_s: 1.5,
            gripper_object_at: None,
            max_connections: 16,
            world: None,
        }
    }
}

/// Faults to inject; each is used once, by the first call it applies to.
#[derive(Debug, Clone, PartialEq)]
pub enum FakeFault {
    /// The next move sends START, then ACTION_ABORT with this sub-code.
    AbortNextMove { sub_code: SubErrorCodes },
    /// The next move is accepted, sends START, then the connection is dropped.
    DropConnectionOnNextMove,
    /// The next move sends START and never ends (for client timeouts).
    StallNextMove,
    /// The next move is accepted and sends START; then the whole arm goes silent:
    /// every later request on every connection is recorded and never answered, and
    /// no notification comes (a hung controller or a half-dead link).
    StallLinkOnNextMove,
    /// The next call of `uid` gets this error reply.
    ErrorReply { uid: u32, code: ErrorCodes, sub_code: SubErrorCodes, text: String },
    /// The next call of `uid` is recorded and never answered.
    NoReply { uid: u32 },
    /// The next call of `uid` is answered after `delay`.
    DelayReply { uid: u32, delay: Duration },
    /// The next reply to `uid` is garbage bytes (bad magic).
    MalformedReply { uid: u32 },
}

impl std::str::FromStr for FakeFault {
    type Err = FakeError;

    /// Flag syntax for `graspd fake-arm --fault …` (uids in hex, 0x optional):
    /// `abort[:SUB]`, `drop`, `stall`, `stall-link`, `error:UID:CODE:SUB[:TEXT]`,
    /// `no-reply:UID`, `delay:UID:MS`, `malformed:UID`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = |reason: &str| FakeError::BadFault { spec: s.to_owned(), reason: reason.to_owned() };
        let parts: Vec<&str> = s.split(':').collect();
        let uid = |i: usize| -> Result<u32, FakeError> {
            let t = parts.get(i).ok_or_else(|| bad("missing function uid"))?;
            u32::from_str_radix(t.trim_start_matches("0x"), 16).map_err(|_| bad("function uid is not hex"))
        };
        let num = |i: usize, what: &str| -> Result<u32, FakeError> {
            parts.get(i).ok_or_else(|| bad(what))?.parse::<u32>().map_err(|_| bad(what))
        };
        let sub = |v: u32| SubErrorCodes::try_from(v as i32).map_err(|_| bad("unknown sub-error code"));
        Ok(match parts[0] {
            "abort" => FakeFault::AbortNextMove {
                sub_code: if parts.len() > 1 { sub(num(1, "sub-code")?)? } else { SubErrorCodes::ControlManualStop },
            },
            "drop" => FakeFault::DropConnectionOnNextMove,
            "stall" => FakeFault::StallNextMove,
            "stall-link" => FakeFault::StallLinkOnNextMove,
            "error" => FakeFault::ErrorReply {
                uid: uid(1)?,
                code: ErrorCodes::try_from(num(2, "error code")? as i32).map_err(|_| bad("unknown error code"))?,
                sub_code: sub(num(3, "sub-code")?)?,
                text: parts.get(4..).map(|t| t.join(":")).unwrap_or_default(),
            },
            "no-reply" => FakeFault::NoReply { uid: uid(1)? },
            "delay" => {
                FakeFault::DelayReply { uid: uid(1)?, delay: Duration::from_millis(u64::from(num(2, "delay in ms")?)) }
            }
            "malformed" => FakeFault::MalformedReply { uid: uid(1)? },
            _ => {
                return Err(bad(
                    "unknown fault kind (abort, drop, stall, stall-link, error, no-reply, delay, malformed)",
                ))
            }
        })
    }
}

/// The `--fault` kinds and the ids they take, for `graspd fake-arm --help`.
pub fn fault_help() -> String {
    let mut out = String::from(
        "Faults (--fault, repeatable; each is used once, by the first call it applies to):\n\
         \x20 abort[:SUB]               the next move sends START, then ABORT with sub-error SUB (default 55, CONTROL_MANUAL_STOP)\n\
         \x20 drop                      the next move sends START, then the connection is dropped\n\
         \x20 stall                     the next move sends START and never ends\n\
         \x20 error:UID:CODE:SUB[:TEXT] the next call of UID gets an error reply\n\
         \x20 no-reply:UID              the next call of UID is never answered\n\
         \x20 delay:UID:MS              the next call of UID is answered MS milliseconds late\n\
         \x20 malformed:UID             the next reply to UID is garbage (bad magic)\n\
         \nFunction uids (hex, 0x optional):\n",
    );
    for uid in uids::ALL {
        out.push_str(&format!("  {uid:#07x}  {}\n", uids::uid_name(*uid)));
    }
    let codes: Vec<String> =
        (0..=4).filter_map(|v| ErrorCodes::try_from(v).ok().map(|c| format!("{v} {}", c.as_str_name()))).collect();
    out.push_str(&format!("\nError codes (CODE): {}", codes.join(", ")));
    out.push_str("\nSub-error codes (SUB):\n");
    let subs: Vec<String> =
        (0..200).filter_map(|v| SubErrorCodes::try_from(v).ok().map(|c| format!("{v} {}", c.as_str_name()))).collect();
    for row in subs.chunks(4) {
        out.push_str(&format!("  {}\n", row.join(", ")));
    }
    out
}

/// One frame the fake received, with the index of its TCP connection (0-based, in accept order).
#[derive(Debug, Clone)]
pub struct RecordedFrame {
    pub connection: usize,
    pub at: Instant,
    pub frame: KortexFrame,
}

impl RecordedFrame {
    pub fn uid(&self) -> u32 {
        self.frame.uid()
    }
    pub fn session_id(&self) -> u16 {
        self.frame.message_info.session_id
    }
}

#[derive(Debug, Clone, Copy)]
struct Motion {
    id: u64,
    from: base::Pose,
    to: base::Pose,
    start: Instant,
    duration: Duration,
}

fn lerp_pose(a: &base::Pose, b: &base::Pose, t: f32) -> base::Pose {
    let l = |x: f32, y: f32| x + (y - x) * t;
    base::Pose {
        x: l(a.x, b.x),
        y: l(a.y, b.y),
        z: l(a.z, b.z),
        theta_x: l(a.theta_x, b.theta_x),
        theta_y: l(a.theta_y, b.theta_y),
        theta_z: l(a.theta_z, b.theta_z),
    }
}

impl Motion {
    fn pose_at(&self, now: Instant) -> base::Pose {
        let t = if self.duration.is_zero() {
            1.0
        } else {
            (now.duration_since(self.start).as_secs_f64() / self.duration.as_secs_f64()).min(1.0) as f32
        };
        lerp_pose(&self.from, &self.to, t)
    }
}

#[derive(Debug, Clone, Copy)]
struct GripperMotion {
    from: f32,
    to: f32,
    start: Instant,
    speed: f32,
}

impl GripperMotion {
    fn at(&self, now: Instant) -> f32 {
        let travel = now.duration_since(self.start).as_secs_f32() * self.speed;
        if self.to >= self.from {
            (self.from + travel).min(self.to)
        } else {
            (self.from - travel).max(self.to)
        }
    }
}

struct ArmSim {
    pose: base::Pose,
    motion: Option<Motion>,
    /// Handle identifier of the action in progress (for notifications).
    motion_handle: base::ActionHandle,
    gripper: GripperMotion,
    state: i32,
    next_motion_id: u64,
}

struct FakeConn {
    index: usize,
    writer: Mutex<TcpStream>,
    session: AtomicU16,
    action_handles: Mutex<Vec<u16>>,
}

impl FakeConn {
    fn send(&self, frame: &KortexFrame) {
        match frame.encode() {
            // One write per frame: the official Python client needs that (§1.2).
            Ok(bytes) => {
                if let Err(e) = lock(&self.writer).write_all(&bytes) {
                    log::debug!("fake arm: write to connection {} failed: {e}", self.index);
                }
            }
            Err(e) => log::error!("fake arm: cannot encode a reply: {e}"),
        }
    }
    fn drop_connection(&self) {
        let _ = lock(&self.writer).shutdown(Shutdown::Both);
    }
}

struct Shared {
    cfg: FakeArmConfig,
    sim: Mutex<ArmSim>,
    frames: Mutex<Vec<RecordedFrame>>,
    faults: Mutex<VecDeque<FakeFault>>,
    /// The open connections (a closed one leaves when its thread ends).
    conns: Mutex<Vec<Arc<FakeConn>>>,
    /// Connections accepted so far, open or not: the next one's index.
    accepted: AtomicUsize,
    next_session: AtomicU16,
    next_handle: AtomicU32,
    sessions_created: AtomicU64,
    shutdown: AtomicBool,
    /// Set by [`FakeFault::StallLinkOnNextMove`]: nothing is answered any more.
    silent: AtomicBool,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Stored actions the fake knows (ids as in Kinova's own simulator).
fn stored_actions() -> Vec<base::Action> {
    ["Retract", "Home", "Zero"]
        .iter()
        .enumerate()
        .map(|(i, name)| base::Action {
            handle: Some(base::ActionHandle {
                identifier: i as u32 + 1,
                action_type: base::ActionType::ReachJointAngles as i32,
                permission: 7,
            }),
            name: (*name).to_owned(),
            ..Default::default()
        })
        .collect()
}

/// The simulated arm server. Dropping it stops it.
pub struct FakeKortexServer {
    addr: SocketAddr,
    shared: Arc<Shared>,
    accept: Option<JoinHandle<()>>,
}

impl FakeKortexServer {
    /// Listens on `addr` (must be loopback; port 0 picks a free one).
    pub fn start(addr: &str, cfg: FakeArmConfig) -> Result<Self, FakeError> {
        // Checked before binding: a fake arm must never be reachable from the network.
        let wanted: SocketAddr = addr.parse().map_err(|e: std::net::AddrParseError| FakeError::BadAddress {
            addr: addr.to_owned(),
            reason: e.to_string(),
        })?;
        if !wanted.ip().is_loopback() {
            return Err(FakeError::NotLoopback(wanted));
        }
        let listener = TcpListener::bind(wanted).map_err(|source| FakeError::Bind { addr: addr.to_owned(), source })?;
        let local = listener.local_addr().map_err(|source| FakeError::Bind { addr: addr.to_owned(), source })?;
        let now = Instant::now();
        let shared = Arc::new(Shared {
            sim: Mutex::new(ArmSim {
                pose: cfg.home_pose,
                motion: None,
                motion_handle: base::ActionHandle::default(),
                gripper: GripperMotion { from: 0.0, to: 0.0, start: now, speed: cfg.gripper_speed_per_s },
                state: common::ArmState::ArmstateServoingReady as i32,
                next_motion_id: 1,
            }),
            cfg,
            frames: Mutex::new(Vec::new()),
            faults: Mutex::new(VecDeque::new()),
            conns: Mutex::new(Vec::new()),
            accepted: AtomicUsize::new(0),
            next_session: AtomicU16::new(0),
            next_handle: AtomicU32::new(0),
            sessions_created: AtomicU64::new(0),
            shutdown: AtomicBool::new(false),
            silent: AtomicBool::new(false),
        });
        let accept = {
            let shared = shared.clone();
            thread::Builder::new()
                .name("fake-arm-accept".into())
                .spawn(move || accept_loop(&listener, &shared))
                .map_err(|source| FakeError::Bind { addr: addr.to_owned(), source })?
        };
        log::info!("fake Kortex arm listening on {local}");
        Ok(Self { addr: local, shared, accept: Some(accept) })
    }

    /// Loopback, free port, default behaviour.
    pub fn start_local(cfg: FakeArmConfig) -> Result<Self, FakeError> {
        Self::start("127.0.0.1:0", cfg)
    }

    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Queues a one-shot fault.
    pub fn inject(&self, fault: FakeFault) {
        lock(&self.shared.faults).push_back(fault);
    }

    /// Every frame received so far, in arrival order.
    pub fn frames(&self) -> Vec<RecordedFrame> {
        lock(&self.shared.frames).clone()
    }

    /// The received frames that command motion (see [`uids::is_motion_uid`]).
    pub fn motion_frames(&self) -> Vec<RecordedFrame> {
        self.frames().into_iter().filter(|f| uids::is_motion_uid(f.uid())).collect()
    }

    pub fn clear_frames(&self) {
        lock(&self.shared.frames).clear();
    }

    pub fn sessions_created(&self) -> u64 {
        self.shared.sessions_created.load(Ordering::SeqCst)
    }

    /// The tool pose now (Kortex units).
    pub fn pose(&self) -> base::Pose {
        let sim = lock(&self.shared.sim);
        current_pose(&sim, Instant::now())
    }

    /// A handle that reads the tool pose now, usable after the server moved (the
    /// simulated camera looks from it).
    pub fn pose_probe(&self) -> impl Fn() -> base::Pose + Send + Sync + 'static {
        let shared = self.shared.clone();
        move || current_pose(&lock(&shared.sim), Instant::now())
    }

    pub fn gripper_position(&self) -> f32 {
        lock(&self.shared.sim).gripper.at(Instant::now())
    }

    pub fn is_moving(&self) -> bool {
        lock(&self.shared.sim).motion.is_some()
    }

    /// Drops every open client connection (as a cable pull would).
    pub fn drop_all_connections(&self) {
        for c in lock(&self.shared.conns).iter() {
            c.drop_connection();
        }
    }

    /// Serves until the process is killed (for `graspd fake-arm`).
    pub fn serve_forever(mut self) -> ! {
        if let Some(t) = self.accept.take() {
            let _ = t.join();
        }
        loop {
            thread::park();
        }
    }
}

impl Drop for FakeKortexServer {
    fn drop(&mut self) {
        self.shared.shutdown.store(true, Ordering::SeqCst);
        // Wake the accept loop with a throwaway connection.
        let _ = TcpStream::connect_timeout(&self.addr, Duration::from_millis(200));
        if let Some(t) = self.accept.take() {
            let _ = t.join();
        }
        self.drop_all_connections();
    }
}

fn accept_loop(listener: &TcpListener, shared: &Arc<Shared>) {
    for stream in listener.incoming() {
        if shared.shutdown.load(Ordering::SeqCst) {
            return;
        }
        let stream = match stream {
            Ok(s) => s,
            Err(e) => {
                log::warn!("fake arm: accept failed: {e}");
                continue;
            }
        };
        let _ = stream.set_nodelay(true);
        let Ok(reader) = stream.try_clone() else {
            continue;
        };
        let conn = {
            let mut conns = lock(&shared.conns);
            if conns.len() >= shared.cfg.max_connections {
                log::warn!(
                    "fake arm: refusing a connection from {:?}: {} are open (the cap)",
                    stream.peer_addr().ok(),
                    conns.len()
                );
                let _ = stream.shutdown(Shutdown::Both);
                continue;
            }
            let c = Arc::new(FakeConn {
                index: shared.accepted.fetch_add(1, Ordering::SeqCst),
                writer: Mutex::new(stream),
                session: AtomicU16::new(0),
                action_handles: Mutex::new(Vec::new()),
            });
            conns.push(c.clone());
            c
        };
        let thread_shared = shared.clone();
        let thread_conn = conn.clone();
        let spawned = thread::Builder::new().name(format!("fake-arm-conn-{}", conn.index)).spawn(move || {
            connection_loop(reader, &thread_conn, &thread_shared);
            lock(&thread_shared.conns).retain(|c| !Arc::ptr_eq(c, &thread_conn));
        });
        if spawned.is_err() {
            conn.drop_connection();
            lock(&shared.conns).retain(|c| !Arc::ptr_eq(c, &conn));
        }
    }
}

fn connection_loop(mut reader: TcpStream, conn: &Arc<FakeConn>, shared: &Arc<Shared>) {
    loop {
        let frame = match read_frame_limited(&mut reader, FAKE_MAX_FRAME_LEN) {
            Ok(f) => f,
            Err(e) => {
                log::debug!("fake arm: connection {} ends: {e}", conn.index);
                conn.drop_connection();
                lock(&conn.action_handles).clear();
                return;
            }
        };
        if uids::is_motion_uid(frame.uid()) {
            log::info!("fake arm: motion command {} on connection {}", uids::uid_name(frame.uid()), conn.index);
        }
        lock(&shared.frames).push(RecordedFrame { connection: conn.index, at: Instant::now(), frame: frame.clone() });
        if frame.frame_type() != Some(FrameType::Request) {
            log::warn!("fake arm: ignoring non-request frame type {}", frame.frame_info.frame_type);
            continue;
        }
        handle_request(&frame, conn, shared);
    }
}

fn take_fault(shared: &Shared, pred: impl Fn(&FakeFault) -> bool) -> Option<FakeFault> {
    let mut q = lock(&shared.faults);
    let i = q.iter().position(pred)?;
    q.remove(i)
}

/// What to do with a request once its reply is built.
enum Reply {
    Ok(Vec<u8>),
    Err(ErrorCodes, SubErrorCodes, String),
}

fn handle_request(req: &KortexFrame, conn: &Arc<FakeConn>, shared: &Arc<Shared>) {
    let uid = req.uid();
    if shared.silent.load(Ordering::SeqCst) {
        log::debug!("fake arm: stalled, not answering {}", uids::uid_name(uid));
        return;
    }
    if take_fault(shared, |f| matches!(f, FakeFault::NoReply { uid: u } if *u == uid)).is_some() {
        log::info!("fake arm: not answering {} (injected)", uids::uid_name(uid));
        return;
    }
    let delay = match take_fault(shared, |f| matches!(f, FakeFault::DelayReply { uid: u, .. } if *u == uid)) {
        Some(FakeFault::DelayReply { delay, .. }) => Some(delay),
        _ => None,
    };
    let malformed = take_fault(shared, |f| matches!(f, FakeFault::MalformedReply { uid: u } if *u == uid)).is_some();
    let injected_error = match take_fault(shared, |f| matches!(f, FakeFault::ErrorReply { uid: u, .. } if *u == uid)) {
        Some(FakeFault::ErrorReply { code, sub_code, text, .. }) => Some(Reply::Err(code, sub_code, text)),
        _ => None,
    };

    let session = conn.session.load(Ordering::SeqCst);
    let mut after: Option<Box<dyn FnOnce() + Send>> = None;
    let reply = if let Some(r) = injected_error {
        r
    } else if uid == uids::CREATE_SESSION {
        create_session(req, conn, shared)
    } else if session == 0 || req.message_info.session_id != session {
        Reply::Err(
            ErrorCodes::ErrorProtocolServer,
            SubErrorCodes::InvalidSession,
            "no valid session on this connection".into(),
        )
    } else {
        serve(req, conn, shared, &mut after)
    };

    let session = conn.session.load(Ordering::SeqCst);
    let frame = match reply {
        Reply::Ok(payload) => KortexFrame::response_to(req, session, payload),
        Reply::Err(code, sub, text) => KortexFrame::error_response_to(req, session, code as u8, sub as u16, &text),
    };
    let send = {
        let conn = conn.clone();
        move || {
            if malformed {
                let _ = lock(&conn.writer).write_all(b"\x00garbage, not a Kortex frame\x00");
            } else {
                conn.send(&frame);
            }
            if uid == uids::CLOSE_SESSION {
                conn.session.store(0, Ordering::SeqCst);
            }
            if let Some(f) = after {
                f();
            }
        }
    };
    match delay {
        Some(d) => {
            let _ = thread::Builder::new().name("fake-arm-delay".into()).spawn(move || {
                thread::sleep(d);
                send();
            });
        }
        None => send(),
    }
}

fn create_session(req: &KortexFrame, conn: &FakeConn, shared: &Shared) -> Reply {
    let info = match session::CreateSessionInfo::decode(&req.payload[..]) {
        Ok(i) => i,
        Err(e) => return Reply::Err(ErrorCodes::ErrorProtocolServer, SubErrorCodes::PayloadDecodingErr, e.to_string()),
    };
    if info.username != shared.cfg.username {
        return Reply::Err(
            ErrorCodes::ErrorDevice,
            SubErrorCodes::UserNotFound,
            format!("no user {:?}", info.username),
        );
    }
    if info.password != shared.cfg.password {
        return Reply::Err(ErrorCodes::ErrorDevice, SubErrorCodes::InvalidPassword, "wrong password".into());
    }
    // Non-zero, increasing session ids; 0 means "no session".
    let mut id = shared.next_session.fetch_add(1, Ordering::SeqCst).wrapping_add(1);
    if id == 0 {
        id = shared.next_session.fetch_add(1, Ordering::SeqCst).wrapping_add(1);
    }
    conn.session.store(id, Ordering::SeqCst);
    shared.sessions_created.fetch_add(1, Ordering::SeqCst);
    log::info!("fake arm: session {id} for {:?} on connection {}", info.username, conn.index);
    Reply::Ok(Vec::new())
}

fn decode<M: Message + Default>(req: &KortexFrame) -> Result<M, Reply> {
    M::decode(&req.payload[..])
        .map_err(|e| Reply::Err(ErrorCodes::ErrorProtocolServer, SubErrorCodes::PayloadDecodingErr, e.to_string()))
}

fn current_pose(sim: &ArmSim, now: Instant) -> base::Pose {
    sim.motion.map(|m| m.pose_at(now)).unwrap_or(sim.pose)
}

fn distance(a: &base::Pose, b: &base::Pose) -> f32 {
    ((a.x - b.x).powi(2) + (a.y - b.y).powi(2) + (a.z - b.z).powi(2)).sqrt()
}

fn serve(
    req: &KortexFrame,
    conn: &Arc<FakeConn>,
    shared: &Arc<Shared>,
    after: &mut Option<Box<dyn FnOnce() + Send>>,
) -> Reply {
    let r = match req.uid() {
        uids::CLOSE_SESSION | uids::KEEP_ALIVE => Ok(Vec::new()),
        uids::ON_NOTIFICATION_ACTION_TOPIC => {
            let id = shared.next_handle.fetch_add(1, Ordering::SeqCst) + 1;
            lock(&conn.action_handles).push(id as u16);
            Ok(common::NotificationHandle { identifier: id }.encode_to_vec())
        }
        uids::UNSUBSCRIBE => decode::<common::NotificationHandle>(req).and_then(|h| {
            let mut hs = lock(&conn.action_handles);
            match hs.iter().position(|x| u32::from(*x) == h.identifier) {
                Some(i) => {
                    hs.remove(i);
                    Ok(Vec::new())
                }
                None => Err(Reply::Err(
                    ErrorCodes::ErrorDevice,
                    SubErrorCodes::EntityNotFound,
                    format!("no subscription {}", h.identifier),
                )),
            }
        }),
        uids::EXECUTE_ACTION => decode::<base::Action>(req).and_then(|a| execute_action(&a, conn, shared, after)),
        uids::EXECUTE_ACTION_FROM_REFERENCE => decode::<base::ActionHandle>(req).and_then(|h| {
            let stored = stored_actions();
            let Some(action) = stored.iter().find(|a| a.handle.map(|x| x.identifier) == Some(h.identifier)) else {
                return Err(Reply::Err(
                    ErrorCodes::ErrorDevice,
                    SubErrorCodes::EntityNotFound,
                    format!("no action {}", h.identifier),
                ));
            };
            let handle = action.handle.unwrap_or_default();
            // Joint actions are simulated as a move to the home pose for any stored action.
            let duration = shared.cfg.home_duration.mul_f64(shared.cfg.time_scale);
            start_motion(shared.cfg.home_pose, duration, handle, conn, shared, after)
        }),
        uids::READ_ALL_ACTIONS => decode::<base::RequestedActionType>(req).map(|t| {
            let list: Vec<_> = stored_actions()
                .into_iter()
                .filter(|a| t.action_type == 0 || a.handle.map(|h| h.action_type) == Some(t.action_type))
                .collect();
            base::ActionList { action_list: list }.encode_to_vec()
        }),
        uids::SEND_GRIPPER_COMMAND => decode::<base::GripperCommand>(req).and_then(|c| gripper_command(&c, shared)),
        uids::GET_MEASURED_GRIPPER_MOVEMENT => {
            let v = lock(&shared.sim).gripper.at(Instant::now());
            Ok(base::Gripper { finger: vec![base::Finger { finger_identifier: 1, value: v }] }.encode_to_vec())
        }
        uids::GET_MEASURED_CARTESIAN_POSE => {
            let sim = lock(&shared.sim);
            Ok(current_pose(&sim, Instant::now()).encode_to_vec())
        }
        uids::GET_ARM_STATE => {
            let state = lock(&shared.sim).state;
            Ok(base::ArmStateInformation { active_state: state, connection: None }.encode_to_vec())
        }
        uids::STOP | uids::STOP_ACTION => {
            abort_motion(shared, SubErrorCodes::ControlManualStop);
            Ok(Vec::new())
        }
        uids::APPLY_EMERGENCY_STOP => {
            abort_motion(shared, SubErrorCodes::RobotInEmergencyStop);
            lock(&shared.sim).state = common::ArmState::ArmstateInFault as i32;
            Ok(Vec::new())
        }
        uids::CLEAR_FAULTS => {
            lock(&shared.sim).state = common::ArmState::ArmstateServoingReady as i32;
            Ok(Vec::new())
        }
        uid => {
            let sub = match uids::service_of(uid) {
                uids::SERVICE_SESSION | uids::SERVICE_BASE => SubErrorCodes::UnsupportedMethod,
                _ => SubErrorCodes::UnsupportedService,
            };
            Err(Reply::Err(ErrorCodes::ErrorProtocolServer, sub, format!("function uid {uid:#x} is not supported")))
        }
    };
    match r {
        Ok(payload) => Reply::Ok(payload),
        Err(reply) => reply,
    }
}

fn in_fault(shared: &Shared) -> bool {
    lock(&shared.sim).state == common::ArmState::ArmstateInFault as i32
}

fn execute_action(
    a: &base::Action,
    conn: &Arc<FakeConn>,
    shared: &Arc<Shared>,
    after: &mut Option<Box<dyn FnOnce() + Send>>,
) -> Result<Vec<u8>, Reply> {
    match &a.action_parameters {
        Some(base::action::ActionParameters::ReachPose(cp)) => {
            let Some(target) = cp.target_pose else {
                return Err(Reply::Err(
                    ErrorCodes::ErrorDevice,
                    SubErrorCodes::InvalidParam,
                    "reach_pose without target_pose".into(),
                ));
            };
            let speed = match cp.constraint.and_then(|c| c.r#type) {
                Some(base::cartesian_trajectory_constraint::Type::Speed(s)) if s.translation > 0.0 => s.translation,
                Some(base::cartesian_trajectory_constraint::Type::Speed(s)) => {
                    return Err(Reply::Err(
                        ErrorCodes::ErrorDevice,
                        SubErrorCodes::ControlInvalidSpeed,
                        format!("translation speed {}", s.translation),
                    ));
                }
                _ => shared.cfg.default_speed_mps,
            };
            let from = {
                let sim = lock(&shared.sim);
                current_pose(&sim, Instant::now())
            };
            let secs = f64::from(distance(&from, &target) / speed) * shared.cfg.time_scale;
            let handle =
                base::ActionHandle { identifier: 0, action_type: base::ActionType::ReachPose as i32, permission: 0 };
            start_motion(target, Duration::from_secs_f64(secs.max(0.0)), handle, conn, shared, after)
        }
        Some(base::action::ActionParameters::SendGripperCommand(c)) => gripper_command(c, shared),
        _ => Err(Reply::Err(
            ErrorCodes::ErrorDevice,
            SubErrorCodes::UnsupportedAction,
            format!("action {:?} is not simulated", a.name),
        )),
    }
}

fn gripper_command(c: &base::GripperCommand, shared: &Shared) -> Result<Vec<u8>, Reply> {
    if c.mode != base::GripperMode::GripperPosition as i32 {
        return Err(Reply::Err(
            ErrorCodes::ErrorDevice,
            SubErrorCodes::UnsupportedOption,
            "the fake gripper only does position mode".into(),
        ));
    }
    let Some(value) = c.gripper.as_ref().and_then(|g| g.finger.first()).map(|f| f.value) else {
        return Err(Reply::Err(
            ErrorCodes::ErrorDevice,
            SubErrorCodes::InvalidParam,
            "gripper command without a finger".into(),
        ));
    };
    if !(0.0..=1.0).contains(&value) {
        return Err(Reply::Err(
            ErrorCodes::ErrorDevice,
            SubErrorCodes::InvalidParam,
            format!("finger position {value} outside 0..1"),
        ));
    }
    let mut sim = lock(&shared.sim);
    let now = Instant::now();
    let from = sim.gripper.at(now);
    let mut to = value;
    if let Some(obj) = shared.cfg.gripper_object_at {
        if to > obj && from <= obj {
            to = obj;
        }
    }
    if let Some(world) = &shared.cfg.world {
        let tool = tool_pose(&current_pose(&sim, now));
        to = lock(world).on_gripper(&tool, f64::from(from), f64::from(to)) as f32;
    }
    let speed = shared.cfg.gripper_speed_per_s / shared.cfg.time_scale.max(1e-6) as f32;
    sim.gripper = GripperMotion { from, to, start: now, speed };
    Ok(Vec::new())
}

/// A Kortex pose as a typed tool pose (the fake's poses are always finite).
fn tool_pose(p: &base::Pose) -> crate::geometry::Pose<crate::geometry::Base, crate::geometry::Tool> {
    super::pose::from_wire(p).unwrap_or_else(|_| crate::geometry::Pose::identity())
}

fn notify_all(shared: &Shared, event: base::ActionEvent, handle: base::ActionHandle, abort: SubErrorCodes) {
    let since = SystemTime::now().duration_since(UNIX_EPOCH).unwrap_or_default();
    let note = base::ActionNotification {
        action_event: event as i32,
        handle: Some(handle),
        timestamp: Some(common::Timestamp { sec: since.as_secs() as u32, usec: since.subsec_micros() }),
        abort_details: abort as i32,
        ..Default::default()
    };
    let payload = note.encode_to_vec();
    // The arm publishes to every subscriber, whichever session moved it (§6.1).
    for c in lock(&shared.conns).iter() {
        let session = c.session.load(Ordering::SeqCst);
        let handles = lock(&c.action_handles).clone();
        for h in handles {
            c.send(&KortexFrame::notification(session, h, uids::ON_NOTIFICATION_ACTION_TOPIC, payload.clone()));
        }
    }
}

/// Ends the motion in progress with ACTION_ABORT, freezing the pose where it is.
fn abort_motion(shared: &Shared, why: SubErrorCodes) {
    let aborted = {
        let mut sim = lock(&shared.sim);
        match sim.motion.take() {
            Some(m) => {
                sim.pose = m.pose_at(Instant::now());
                Some(sim.motion_handle)
            }
            None => None,
        }
    };
    if let Some(h) = aborted {
        notify_all(shared, base::ActionEvent::ActionAbort, h, why);
    }
}

fn start_motion(
    target: base::Pose,
    duration: Duration,
    handle: base::ActionHandle,
    conn: &Arc<FakeConn>,
    shared: &Arc<Shared>,
    after: &mut Option<Box<dyn FnOnce() + Send>>,
) -> Result<Vec<u8>, Reply> {
    if in_fault(shared) {
        return Err(Reply::Err(ErrorCodes::ErrorDevice, SubErrorCodes::RobotInFault, "robot in fault".into()));
    }
    // A new action pre-empts the one in progress.
    abort_motion(shared, SubErrorCodes::ControlManualStop);
    let fault = take_fault(shared, |f| {
        matches!(
            f,
            FakeFault::AbortNextMove { .. }
                | FakeFault::DropConnectionOnNextMove
                | FakeFault::StallNextMove
                | FakeFault::StallLinkOnNextMove
        )
    });
    let mut target = target;
    let mut duration = duration;
    let mut collision = None;
    let id = {
        let mut sim = lock(&shared.sim);
        let now = Instant::now();
        let id = sim.next_motion_id;
        sim.next_motion_id += 1;
        let from = current_pose(&sim, now);
        if let Some(world) = &shared.cfg.world {
            let mut w = lock(world);
            let opening = w.gripper.opening_at(f64::from(sim.gripper.at(now)));
            // The move ends where a finger meets something, and the arm faults there.
            if let Some((f, what)) = w.on_move(&tool_pose(&from), &tool_pose(&target), opening) {
                log::warn!("fake arm: collision with {what} at {:.0}% of the move", f * 100.0);
                target = lerp_pose(&from, &target, f as f32);
                duration = duration.mul_f64(f);
                collision = Some(what);
            }
        }
        sim.motion = Some(Motion { id, from, to: target, start: now, duration });
        sim.motion_handle = handle;
        id
    };
    let shared = shared.clone();
    let conn = conn.clone();
    // Notifications go out after the reply, from a timer thread.
    *after = Some(Box::new(move || {
        let _ = thread::Builder::new().name("fake-arm-motion".into()).spawn(move || {
            notify_all(&shared, base::ActionEvent::ActionStart, handle, SubErrorCodes::SubErrorNone);
            match fault {
                Some(FakeFault::AbortNextMove { sub_code }) => {
                    thread::sleep(duration / 2);
                    abort_motion(&shared, sub_code);
                    return;
                }
                Some(FakeFault::DropConnectionOnNextMove) => {
                    thread::sleep(duration / 2);
                    log::info!("fake arm: dropping connection {} mid-move (injected)", conn.index);
                    conn.drop_connection();
                    // Like the real arm on connection loss, stop the motion.
                    abort_motion(&shared, SubErrorCodes::DeviceDisconnected);
                    return;
                }
                Some(FakeFault::StallNextMove) => return,
                Some(FakeFault::StallLinkOnNextMove) => {
                    log::info!("fake arm: the link stalls (injected)");
                    shared.silent.store(true, Ordering::SeqCst);
                    return;
                }
                _ => {}
            }
            if collision.is_some() {
                thread::sleep(duration);
                abort_motion(&shared, SubErrorCodes::RobotInFault);
                lock(&shared.sim).state = common::ArmState::ArmstateInFault as i32;
                return;
            }
            thread::sleep(duration);
            let finished = {
                let mut sim = lock(&shared.sim);
                match sim.motion {
                    Some(m) if m.id == id => {
                        sim.pose = m.to;
                        sim.motion = None;
                        true
                    }
                    _ => false, // stopped or pre-empted meanwhile
                }
            };
            if finished {
                notify_all(&shared, base::ActionEvent::ActionEnd, handle, SubErrorCodes::SubErrorNone);
            }
        });
    }));
    Ok(Vec::new())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arm::kortex::codec::read_frame;

    fn raw_call(s: &mut TcpStream, session: u16, id: u16, uid: u32, payload: Vec<u8>) -> KortexFrame {
        s.write_all(&KortexFrame::request(session, id, uid, payload).encode().unwrap()).unwrap();
        read_frame(s).unwrap()
    }

    #[test]
    fn speaks_the_documented_session_flow_and_errors() {
        let fake = FakeKortexServer::start_local(FakeArmConfig::default()).unwrap();
        let mut s = TcpStream::connect(fake.addr()).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        // A call without a session is refused.
        let r = raw_call(&mut s, 0, 1, uids::GET_ARM_STATE, vec![]);
        assert_eq!((r.frame_info.error_code, r.frame_info.sub_error_code), (1, SubErrorCodes::InvalidSession as u16));
        // Wrong password.
        let bad =
            session::CreateSessionInfo { username: "admin".into(), password: "nope".into(), ..Default::default() };
        let r = raw_call(&mut s, 0, 2, uids::CREATE_SESSION, bad.encode_to_vec());
        assert_eq!(r.frame_info.sub_error_code, SubErrorCodes::InvalidPassword as u16);
        // Good session: the id is in the reply's upper message_info bits.
        let good =
            session::CreateSessionInfo { username: "admin".into(), password: "admin".into(), ..Default::default() };
        let r = raw_call(&mut s, 0, 3, uids::CREATE_SESSION, good.encode_to_vec());
        assert!(!r.is_error());
        let sid = r.message_info.session_id;
        assert_ne!(sid, 0);
        assert_eq!(r.message_info.message_id, 3);
        assert_eq!(r.service_info.to_word(), 0x1001_0001);
        // Unknown uids get the doc's error reply.
        let r = raw_call(&mut s, sid, 4, 0x2002a, vec![]);
        assert_eq!(
            (r.frame_info.error_code, r.frame_info.sub_error_code),
            (1, SubErrorCodes::UnsupportedMethod as u16)
        );
        let r = raw_call(&mut s, sid, 5, 0x170001, vec![]);
        assert_eq!(r.frame_info.sub_error_code, SubErrorCodes::UnsupportedService as u16);
        assert_eq!(fake.frames().len(), 5);
        assert_eq!(fake.sessions_created(), 1);
    }

    #[test]
    fn garbage_from_a_client_drops_only_that_connection() {
        let fake = FakeKortexServer::start_local(FakeArmConfig::default()).unwrap();
        for junk in [
            &b"hello"[..],
            &[0u8; 64][..],
            &[0x07, 0x78, 0x45, 0x74, 0x52, 0x6f, 0x4b, 0x07, 0, 0, 0, 3, 0xff, 0xff, 0xff][..],
        ] {
            let mut s = TcpStream::connect(fake.addr()).unwrap();
            s.write_all(junk).unwrap();
            drop(s);
        }
        let mut s = TcpStream::connect(fake.addr()).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let good =
            session::CreateSessionInfo { username: "admin".into(), password: "admin".into(), ..Default::default() };
        assert!(!raw_call(&mut s, 0, 1, uids::CREATE_SESSION, good.encode_to_vec()).is_error());
    }

    #[test]
    fn fault_flags_parse() {
        assert_eq!("drop".parse::<FakeFault>().unwrap(), FakeFault::DropConnectionOnNextMove);
        assert_eq!(
            "abort:56".parse::<FakeFault>().unwrap(),
            FakeFault::AbortNextMove { sub_code: SubErrorCodes::ControlOutsideWorkspace }
        );
        assert_eq!(
            "error:0x20030:3:22:robot in fault".parse::<FakeFault>().unwrap(),
            FakeFault::ErrorReply {
                uid: 0x20030,
                code: ErrorCodes::ErrorDevice,
                sub_code: SubErrorCodes::RobotInFault,
                text: "robot in fault".into()
            }
        );
        assert_eq!(
            "delay:200af:150".parse::<FakeFault>().unwrap(),
            FakeFault::DelayReply { uid: 0x200af, delay: Duration::from_millis(150) }
        );
        for bad in ["", "explode", "error:zz:3:22", "abort:9999", "delay:200af"] {
            assert!(bad.parse::<FakeFault>().is_err(), "{bad:?}");
        }
    }

    #[test]
    fn refuses_non_loopback_addresses() {
        // Refused before anything is bound.
        assert!(matches!(
            FakeKortexServer::start("0.0.0.0:0", FakeArmConfig::default()),
            Err(FakeError::NotLoopback(_))
        ));
        assert!(matches!(
            FakeKortexServer::start("localhost:x", FakeArmConfig::default()),
            Err(FakeError::BadAddress { .. })
        ));
    }
}
