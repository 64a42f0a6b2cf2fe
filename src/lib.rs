//! graspd: tell a robot arm what to grasp.
//!
//! One module per pipeline stage; each hardware boundary is a trait with a real and a fake
//! implementation. Imports go one way, down this list (no module imports one above it):
//!
//! * [`sim`]: the simulated cell (a scene the camera renders and the fake arm touches),
//!   which runs the daemon's pipeline end to end;
//! * [`daemon`]: `graspd run` and dry-run: the pipeline, threads, command policy, records;
//! * [`config`]: `graspd.toml`, every stage's settings, located errors;
//! * [`calibrate`]: hand-eye sample collection (it moves the arm and reads the camera);
//! * [`eval`] and [`annotate`]: scoring packages, and the annotated working image;
//! * the stages: [`camera`], [`model`], [`arm`] (the fake arm included), [`command`],
//!   [`geometry`] (math only: frames, intrinsics, hand-eye, pixel → pose);
//! * leaves: [`grasp`] (the grasp rectangle), [`clock`], [`logging`].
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
