//! The fake arm's server: [`FakeKortexServer`] listens on loopback, accepts up to
//! `max_connections` connections (one thread each), records every frame, hands requests
//! to the request handler, and stops when dropped. The state all connections share
//! lives here.

use std::collections::VecDeque;
use std::io::Write;
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU16, AtomicU32, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use super::gripper::GripperMotion;
use super::requests::handle_request;
use super::state::{current_pose, ArmSim};
use super::{lock, FakeArmConfig, FakeError, FakeFault, RecordedFrame, FAKE_MAX_FRAME_LEN};
use crate::arm::kortex::codec::{read_frame_limited, FrameType, KortexFrame};
use crate::arm::kortex::proto::{base, common};
use crate::arm::kortex::uids;

pub(super) struct FakeConn {
    pub(super) index: usize,
    pub(super) writer: Mutex<TcpStream>,
    pub(super) session: AtomicU16,
    pub(super) action_handles: Mutex<Vec<u16>>,
}

impl FakeConn {
    pub(super) fn send(&self, frame: &KortexFrame) {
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
    pub(super) fn drop_connection(&self) {
        let _ = lock(&self.writer).shutdown(Shutdown::Both);
    }
}

pub(super) struct Shared {
    pub(super) cfg: FakeArmConfig,
    pub(super) sim: Mutex<ArmSim>,
    pub(super) frames: Mutex<Vec<RecordedFrame>>,
    pub(super) faults: Mutex<VecDeque<FakeFault>>,
    /// The open connections (a closed one leaves when its thread ends).
    pub(super) conns: Mutex<Vec<Arc<FakeConn>>>,
    /// Connections accepted so far, open or not: the next one's index.
    pub(super) accepted: AtomicUsize,
    pub(super) next_session: AtomicU16,
    pub(super) next_handle: AtomicU32,
    pub(super) sessions_created: AtomicU64,
    pub(super) shutdown: AtomicBool,
    /// Set by [`FakeFault::StallLinkOnNextMove`]: nothing is answered any more.
    pub(super) silent: AtomicBool,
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

#[cfg(test)]
mod tests {
    use crate::arm::kortex::proto::session;
    use prost::Message;

    use super::super::raw_call;
    use super::*;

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
