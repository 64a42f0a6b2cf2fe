//! The pipeline that joins the stages: threads, channels, per-command results.
pub mod annotate;
pub mod pipeline;
