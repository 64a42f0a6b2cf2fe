//! graspd: tell a robot arm what to grasp.
//!
//! One module per pipeline stage; each hardware boundary is a trait with a real and a fake
//! implementation. Imports go downward only:
//!
//! * leaves: [`grasp`] (the grasp rectangle), [`clock`], [`logging`];
//! * stages: [`camera`], [`model`], [`geometry`] (math only: frames, intrinsics, hand-eye,
//!   pixel → pose), [`arm`], [`command`];
//! * built on the stages: [`annotate`] (what the model saw and decided, drawn), [`config`],
//!   [`eval`], [`sim`] (the simulated cell);
//! * applications: [`daemon`] (`graspd run`, dry-run), [`calibrate`] (hand-eye sample
//!   collection: it moves the arm and reads the camera).
pub mod annotate;
pub mod arm;
pub mod calibrate;
pub mod camera;
pub mod clock;
pub mod command;
pub mod config;
pub mod daemon;
pub mod eval;
pub mod geometry;
pub mod grasp;
pub mod logging;
pub mod model;
pub mod sim;
