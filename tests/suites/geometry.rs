//! Integration tests: geometry: pixel to pose, the grasp metric, hand-eye solvers, calibration collection.
//!
//! One test binary per area (each links graspd, and with the default feature libtorch);
//! each module is one file in tests/, named as its tests are (`cargo test --test geometry geometry_pixel_to_pose::`).

/// Helpers shared by this binary's modules.
#[path = "../geometry/common.rs"]
mod common;
#[path = "../geometry_collect.rs"]
mod geometry_collect;
#[path = "../geometry_handeye.rs"]
mod geometry_handeye;
#[path = "../geometry_metric.rs"]
mod geometry_metric;
#[path = "../geometry_pixel_to_pose.rs"]
mod geometry_pixel_to_pose;
