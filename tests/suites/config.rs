//! Integration tests: configuration files and hostile input: located errors, old keys, fuzzing.
//!
//! One test binary per area (each links graspd, and with the default feature libtorch);
//! each module is one file in tests/, named as its tests are (`cargo test --test config config_check::`).

#[path = "../config_check.rs"]
mod config_check;
#[path = "../fuzz.rs"]
mod fuzz;
