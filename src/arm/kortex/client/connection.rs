//! One TCP connection to the arm: message ids and the reply routes, one call (send,
//! then wait for its reply, the interrupt, or the timeout), the dispatch of received
//! responses and notifications, and the connection's two threads: the reader and the
//! keep-alive ticker.

use std::collections::HashMap;
use std::io::Write;
use std::net::{Shutdown, TcpStream};
use std::sync::atomic::{AtomicU16, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use crossbeam_channel::{bounded, RecvTimeoutError, Sender};
use prost::Message;

use super::{lock, KortexError};
use crate::arm::kortex::codec::{read_frame, FrameType, KortexFrame};
use crate::arm::kortex::proto::base;
use crate::arm::kortex::uids;
use crate::arm::Interrupt;

/// Idle time after which a KeepAlive is sent (the official client's 150 ms).
pub const KEEP_ALIVE_IDLE: Duration = Duration::from_millis(150);
/// KeepAlive call timeout: 0.8 × the idle period, as the official client.
const KEEP_ALIVE_TIMEOUT: Duration = Duration::from_millis(120);
const KEEP_ALIVE_TICK: Duration = Duration::from_millis(10);

/// Waits look at the interrupt this often.
pub(super) const WAIT_SLICE: Duration = Duration::from_millis(5);

/// Reply routes of one connection. `alive` is flipped under the same lock
/// that guards the maps, so a waiter registered after the connection died is
/// refused instead of waiting forever.
pub(super) struct Routes {
    pub(super) alive: bool,
    pub(super) dead_reason: String,
    pub(super) next_id: u16,
    pub(super) pending: HashMap<u16, Sender<KortexFrame>>,
    pub(super) action_subs: HashMap<u16, Sender<base::ActionNotification>>,
}

pub(super) struct Connection {
    pub(super) generation: u64,
    pub(super) interrupt: Interrupt,
    /// The client's count of motion frames written to the arm (all connections).
    pub(super) motion_sent: Arc<AtomicU64>,
    pub(super) writer: Mutex<TcpStream>,
    pub(super) session_id: AtomicU16,
    pub(super) routes: Mutex<Routes>,
    pub(super) last_sent: Mutex<Instant>,
}

impl Connection {
    /// A live connection with no session yet and nothing in flight.
    pub(super) fn new(
        generation: u64,
        stream: TcpStream,
        interrupt: Interrupt,
        motion_sent: Arc<AtomicU64>,
    ) -> Connection {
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

    pub(super) fn is_alive(&self) -> bool {
        lock(&self.routes).alive
    }

    pub(super) fn session(&self) -> u16 {
        self.session_id.load(Ordering::SeqCst)
    }

    /// Marks the connection dead and wakes every waiter and subscriber.
    pub(super) fn kill(&self, reason: &str) {
        self.end(reason, true);
    }

    /// Ends the connection; `lost` says whether that is a fault (logged as a
    /// warning) or our own close (not a loss, logged at debug).
    pub(super) fn end(&self, reason: &str, lost: bool) {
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

    pub(super) fn dead_reason(&self) -> String {
        lock(&self.routes).dead_reason.clone()
    }

    /// Picks the next free message id (wrapping, skipping ids in flight).
    pub(super) fn register(&self, call: &'static str, tx: Sender<KortexFrame>) -> Result<u16, KortexError> {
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

    pub(super) fn unregister(&self, id: u16) {
        lock(&self.routes).pending.remove(&id);
    }

    /// Sends one request and waits for its reply payload. Once the interrupt is
    /// raised, calls other than Stop and the session's own upkeep are refused
    /// unsent, and a wait in progress ends at once.
    pub(super) fn call(&self, uid: u32, payload: Vec<u8>, timeout: Duration) -> Result<Vec<u8>, KortexError> {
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
    pub(super) fn dispatch(&self, frame: KortexFrame) {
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

pub(super) fn reader_loop(mut stream: TcpStream, conn: &Connection) {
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

pub(super) fn keep_alive_loop(conn: &Connection) {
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
    use crossbeam_channel::unbounded;
    use std::net::TcpListener;

    fn test_conn() -> (Connection, TcpStream) {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let a = TcpStream::connect(l.local_addr().unwrap()).unwrap();
        let (b, _) = l.accept().unwrap();
        let conn = Connection::new(1, a, Interrupt::default(), Arc::default());
        (conn, b)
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
            f.frame_info = crate::arm::kortex::codec::FrameInfo::from_word(next() as u32);
            f.message_info = crate::arm::kortex::codec::MessageInfo::from_word((next() as u32) & 0xFFFF_0003);
            f.service_info = crate::arm::kortex::codec::ServiceInfo::from_word(next() as u32 & 0xF002_FFFF);
            f.payload = (0..next() % 24).map(|_| next() as u8).collect();
            conn.dispatch(f);
        }
    }
}
