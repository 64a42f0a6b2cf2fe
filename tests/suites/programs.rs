//! Integration tests: the `graspd` binary as a user runs it: subcommands, eval, the README's demo.
//!
//! One test binary per area (each links graspd, and with the default feature libtorch);
//! each module is one file in tests/, named as its tests are (`cargo test --test programs cli::`).

#[path = "../cli.rs"]
mod cli;
#[path = "../eval_cli.rs"]
mod eval_cli;
#[path = "../readme_demo.rs"]
mod readme_demo;
