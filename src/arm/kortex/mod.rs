//! Kinova Kortex API over TCP 10000, written from the wire facts in
//! shared/docs/kortex-wire.md (no Kinova SDK).
pub mod codec;
pub mod proto;
pub mod uids;
