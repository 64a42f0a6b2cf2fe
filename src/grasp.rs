//! The planar grasp rectangle, the one type that model, geometry, eval and annotation share.
//!
//! A grasp (x, y, w, h, θ°) in some image's pixels (x right, y down) is the rectangle
//! `cv2.boxPoints(((x, y), (w, h), θ))`, VCoT's convention: centre (x, y), the w side (the
//! gripper opening) along (cos θ, sin θ), the h side (the jaw size) perpendicular. Which image
//! it lives in (the 416-px working image or the camera frame) is the caller's to say:
//! `geometry::WorkingImageMap` maps between the two.

use serde::{Deserialize, Serialize};

/// A grasp rectangle in pixels, θ in degrees (see the module comment).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GraspRect {
    pub x: f64,
    pub y: f64,
    pub w: f64,
    pub h: f64,
    pub theta_deg: f64,
}

impl GraspRect {
    pub fn new(x: f64, y: f64, w: f64, h: f64, theta_deg: f64) -> Self {
        GraspRect { x, y, w, h, theta_deg }
    }

    /// Corners in `cv2.boxPoints` order: centre + R(θ)·(∓w/2, ±h/2) as
    /// (−w/2, +h/2), (−w/2, −h/2), (+w/2, −h/2), (+w/2, +h/2).
    pub fn corners(&self) -> [[f64; 2]; 4] {
        let t = self.theta_deg.to_radians();
        let (s, c) = t.sin_cos();
        let p = |dx: f64, dy: f64| [self.x + c * dx - s * dy, self.y + s * dx + c * dy];
        let (hw, hh) = (self.w / 2.0, self.h / 2.0);
        [p(-hw, hh), p(-hw, -hh), p(hw, -hh), p(hw, hh)]
    }

    /// |w·h|, the rectangle's area.
    pub fn area(&self) -> f64 {
        (self.w * self.h).abs()
    }

    /// Whether every field is a finite number.
    pub fn is_finite(&self) -> bool {
        [self.x, self.y, self.w, self.h, self.theta_deg].iter().all(|v| v.is_finite())
    }
}
