//! Integration tests: the daemon: end to end, its wiring, stop with a stalled link, systemd notify and the unit.
//!
//! One test binary per area (each links graspd, and with the default feature libtorch);
//! each module is one file in tests/, named as its tests are (`cargo test --test daemon daemon_e2e::`).

/// Helpers shared by this binary's modules.
#[path = "../daemon/common.rs"]
mod common;
#[path = "../daemon_e2e.rs"]
mod daemon_e2e;
#[path = "../daemon_lift_check.rs"]
mod daemon_lift_check;
#[path = "../daemon_notify.rs"]
mod daemon_notify;
#[path = "../daemon_service.rs"]
mod daemon_service;
#[path = "../daemon_stop_wins.rs"]
mod daemon_stop_wins;
#[path = "../systemd_unit.rs"]
mod systemd_unit;
