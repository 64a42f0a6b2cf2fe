//! Integration tests: the Kortex link against the fake arm: sessions, faults, the grasp sequence, `graspd fake-arm`.
//!
//! One test binary per area (each links graspd, and with the default feature libtorch);
//! each module is one file in tests/, named as its tests are (`cargo test --test arm arm_session::`).

#[path = "../arm_faults.rs"]
mod arm_faults;
#[path = "../arm_grasp.rs"]
mod arm_grasp;
#[path = "../arm_session.rs"]
mod arm_session;
/// Helpers shared by this binary's modules.
#[path = "../arm/common.rs"]
mod common;
#[path = "../fake_arm_cli.rs"]
mod fake_arm_cli;
