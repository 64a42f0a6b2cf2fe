//! A simulated cell: tabletop scenes in the base frame, drawn through graspd's own
//! camera model, for synthetic training data and closed-loop trials without hardware.
//!
//! * [`scene`]: objects (kinds a Robotiq 2F-85 can grasp), the scene file, the seeded
//!   generator and its splits.
//! * [`render`]: a per-pixel ray caster through the configured intrinsics *with* their
//!   distortion model and a camera pose in the base frame.
//! * [`labels`]: an object's visible box and its grasp rectangles in working-image pixels.
//! * [`dataset`]: `graspd sim dataset` (PNG working images + `labels.jsonl`).
//!
//! Units: metres and radians in the base frame (z up, table plane at `table_z_m`).

use std::path::PathBuf;

pub mod camera;
pub mod cell;
pub mod dataset;
pub mod labels;
pub mod render;
pub mod scene;
mod solids;
pub mod trial;
pub mod world;

pub use render::{RenderOutput, Renderer, View};
pub use scene::{Colour, Kind, Scene, SceneObject, Split, TableStyle};

/// Everything that can go wrong in this module.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("cannot read {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("scene file {path}: {message}")]
    SceneFile { path: PathBuf, message: String },
    #[error("{0}")]
    BadArgument(String),
    #[error(transparent)]
    Geometry(#[from] crate::geometry::GeometryError),
    #[error(transparent)]
    Model(#[from] crate::model::ModelError),
    #[error("cannot write {path}: {message}")]
    Write { path: PathBuf, message: String },
}

/// A small deterministic generator (SplitMix64): the same seed gives the same scenes on
/// every platform and build, which a dataset contract needs and `rand` does not promise
/// across versions.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed)
    }

    /// An independent stream for item `index` of stream `seed` (scenes can then be made
    /// in any order or in parallel and stay identical).
    pub fn derive(seed: u64, stream: &str, index: u64) -> Rng {
        let mut h = 0xcbf2_9ce4_8422_2325u64; // FNV-1a over the stream name
        for b in stream.bytes() {
            h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
        let mut r = Rng(seed ^ h.rotate_left(17) ^ index.wrapping_mul(0x9e37_79b9_7f4a_7c15));
        r.next_u64();
        r
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.f64()
    }

    /// Uniform integer in [0, n).
    pub fn below(&mut self, n: usize) -> usize {
        (((self.next_u64() >> 32) * n as u64) >> 32) as usize
    }

    pub fn chance(&mut self, p: f64) -> bool {
        self.f64() < p
    }

    pub fn pick<'a, T>(&mut self, items: &'a [T]) -> &'a T {
        &items[self.below(items.len())]
    }

    /// Roughly normal (sum of uniforms), mean 0 and standard deviation `sd`.
    pub fn gauss(&mut self, sd: f64) -> f64 {
        let s: f64 = (0..4).map(|_| self.f64()).sum::<f64>() - 2.0;
        s * sd * (3.0f64).sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rng_is_reproducible_and_streams_differ() {
        let a: Vec<u64> = (0..4)
            .map({
                let mut r = Rng::derive(7, "seen", 3);
                move |_| r.next_u64()
            })
            .collect();
        let b: Vec<u64> = (0..4)
            .map({
                let mut r = Rng::derive(7, "seen", 3);
                move |_| r.next_u64()
            })
            .collect();
        let c: Vec<u64> = (0..4)
            .map({
                let mut r = Rng::derive(7, "seen", 4);
                move |_| r.next_u64()
            })
            .collect();
        assert_eq!(a, b);
        assert_ne!(a, c);
        let mut r = Rng::new(1);
        for _ in 0..1000 {
            let v = r.f64();
            assert!((0.0..1.0).contains(&v));
            assert!(r.below(5) < 5);
        }
    }
}
