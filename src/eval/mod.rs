//! Offline scoring of a model package with VCoT-Grasp's metric.

pub mod dataset;
pub mod metric;
pub mod prelabel;
pub mod run;
pub mod torchfile;
