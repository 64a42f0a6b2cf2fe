//! `FakeKortexServer`: a simulated Gen3 base that speaks the real Kortex wire
//! protocol on a loopback TCP port, for tests and `graspd fake-arm`.
//!
//! It assigns sessions, answers the calls graspd uses, simulates Cartesian
//! moves over time (the pose interpolates to the target at the requested
//! speed; ACTION_START then ACTION_END notifications), a gripper, the arm
//! state, and injected faults. Every frame it receives is recorded.
//!
//! - `server`: the loopback listener, one thread per connection, frame recording, and
//!   [`FakeKortexServer`], the handle tests and `graspd fake-arm` hold;
//! - `requests`: one request to one reply: sessions, the calls the fake answers, the
//!   per-call faults (no reply, late reply, error reply, garbage);
//! - `motion`: actions: moves simulated over time, pre-emption and stops, the
//!   ACTION_* notifications, the move faults and the scene's collisions;
//! - `gripper`: the simulated gripper (position mode, closing on an object);
//! - `state`: the simulated arm's state: pose, the move in progress, stored actions;
//! - `fault`: [`FakeFault`], the faults to inject, their `--fault` syntax and help.
//!
//! This file: the fake's configuration, its error type, and the frames it records.

mod fault;
mod gripper;
mod motion;
mod requests;
mod server;
mod state;

use std::net::SocketAddr;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use thiserror::Error;

use super::codec::KortexFrame;
use super::proto::base;
use crate::geometry::{Base, Pose, Tool};

pub use fault::{fault_help, FakeFault};
pub use server::FakeKortexServer;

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
    pub world: Option<Arc<Mutex<dyn FakeWorld>>>,
}

/// What the fake arm's tool meets: the simulated cell (`sim::world::World`) implements it, so
/// that the fake arm can stop its fingers on an object and fault on a collision without the
/// arm module depending on the simulator.
pub trait FakeWorld: Send + std::fmt::Debug {
    /// The gap between the fingers (m) at gripper position `position` (0 open … 1 closed).
    fn opening_at(&self, position: f64) -> f64;
    /// A tool move from `from` to `to` with the fingers `opening_m` apart: where along it
    /// (0..1) a finger meets something, and what, or `None` for a free move.
    fn on_move(&mut self, from: &Pose<Base, Tool>, to: &Pose<Base, Tool>, opening_m: f64) -> Option<(f64, String)>;
    /// The gripper moving from position `from` to `to` at `tool`: where the fingers stop.
    fn on_gripper(&mut self, tool: &Pose<Base, Tool>, from: f64, to: f64) -> f64;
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

fn lock<T: ?Sized>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// One request on a raw stream, and the frame that answers it (for the unit tests).
#[cfg(test)]
fn raw_call(s: &mut std::net::TcpStream, session: u16, id: u16, uid: u32, payload: Vec<u8>) -> KortexFrame {
    use std::io::Write;
    s.write_all(&KortexFrame::request(session, id, uid, payload).encode().unwrap()).unwrap();
    super::codec::read_frame(s).unwrap()
}
