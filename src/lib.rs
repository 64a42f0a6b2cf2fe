//! graspd: tell a robot arm what to grasp.
//!
//! One module per pipeline stage; each hardware boundary is a trait with a real
//! and a fake implementation.
pub mod arm;
pub mod camera;
pub mod command;
pub mod config;
pub mod daemon;
pub mod eval;
pub mod geometry;
pub mod grasp;
pub mod logging;
pub mod model;
pub mod sim;
