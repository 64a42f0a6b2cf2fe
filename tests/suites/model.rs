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
#[path = "../triton/harness.rs"]
mod triton_harness;
// The sim suite's small cell (a 160x120 camera: debug builds render it fast), for model_remote's trials.
#[allow(dead_code)]
#[path = "../sim/common.rs"]
mod sim_common;
