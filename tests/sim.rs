//! The simulated cell, end to end through the `graspd` binary and the library.
//! One test binary (each links libtorch), one module per part.

mod sim {
    pub mod common;
}
#[path = "sim/dataset.rs"]
mod dataset;
#[cfg(feature = "libtorch")]
#[path = "sim/trained.rs"]
mod trained;
#[path = "sim/trial.rs"]
mod trial;
