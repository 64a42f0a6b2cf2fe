//! Shared helpers for the geometry integration tests: a small deterministic RNG and
//! synthetic camera poses.
#![allow(dead_code)]

use std::path::PathBuf;

use graspd::geometry::frames::{Base, Camera, Pose};
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Path of a fixture under tests/geometry/.
pub fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/geometry").join(name)
}

/// SplitMix64 + Box–Muller: deterministic, no dependency.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
    pub fn unit_vector(&mut self) -> Vector3<f64> {
        loop {
            let v = Vector3::new(self.normal(), self.normal(), self.normal());
            if v.norm() > 1e-6 {
                return v.normalize();
            }
        }
    }
}

/// A camera at `eye` whose optical axis (z) points at `target`; image x is as close to
/// `right_hint` as the axis allows.
pub fn look_at(eye: Vector3<f64>, target: Vector3<f64>, right_hint: Vector3<f64>) -> Pose<Base, Camera> {
    let z = (target - eye).normalize();
    let x = (right_hint - z * right_hint.dot(&z)).normalize();
    let y = z.cross(&x);
    let r = Matrix3::from_columns(&[x, y, z]);
    Pose::from_parts(Rotation3::from_matrix_unchecked(r), eye)
}

pub fn iso(r: Rotation3<f64>, t: Vector3<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::from(t), UnitQuaternion::from_rotation_matrix(&r))
}

/// A rigid perturbation: rotation by N(0, σ_rot) per axis (radians), translation N(0, σ_t) per axis (metres).
pub fn noise(rng: &mut Rng, sigma_rot: f64, sigma_t: f64) -> Isometry3<f64> {
    let w = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * sigma_rot;
    let t = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * sigma_t;
    Isometry3::from_parts(Translation3::from(t), UnitQuaternion::from_scaled_axis(w))
}
