//! Offline scoring of a model package with VCoT-Grasp's metric.

pub mod metric;
