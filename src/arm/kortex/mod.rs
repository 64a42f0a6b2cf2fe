//! Kinova Kortex API over TCP 10000, written from the wire facts in
//! shared/docs/kortex-wire.md (no Kinova SDK).
//!
//! - [`codec`]: stream framing and header bit layouts;
//! - [`proto`]: prost types from our own `.proto` subset;
//! - [`client`]: sessions, calls, notifications, keep-alive, reconnect;
//! - [`pose`]: `Pose<Base, Tool>` ⇄ the `Base.Pose` message, the one wire conversion;
//! - [`fake`]: a simulated arm speaking the same protocol, for tests and `graspd fake-arm`.
mod arm_impl;
pub mod client;
pub mod codec;
pub mod fake;
pub mod pose;
pub mod proto;
pub mod uids;

pub use client::{ActionSubscription, KortexClient, KortexConfig, KortexError};
pub use fake::{FakeArmConfig, FakeFault, FakeKortexServer, RecordedFrame};
