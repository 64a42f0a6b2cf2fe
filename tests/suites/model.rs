//! Integration tests: the VCoT runtime on libtorch: parity with the HF reference, packages, kernels.
//!
//! One test binary per area (each links graspd, and with the default feature libtorch);
//! each module is one file in tests/, named as its tests are (`cargo test --test model model_parity::`).

#[path = "../model_kernels.rs"]
mod model_kernels;
#[path = "../model_package.rs"]
mod model_package;
#[path = "../model_parity.rs"]
mod model_parity;
#[path = "../model_remote.rs"]
mod model_remote;
