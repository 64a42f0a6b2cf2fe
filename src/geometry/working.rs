//! The camera frame ↔ 416×416 working-image mapping (square region of interest, then an
//! isotropic resize), and its exact inverse.
//!
//! Pixel convention: integer coordinates are pixel *centres* (OpenCV), and a resize maps
//! pixel areas onto pixel areas (PIL and cv2.resize both do), so a camera pixel u maps to
//! (u − x0 + ½)·s − ½ with s = working/side. Dropping the ½ terms (the demo's plain
//! "multiply by m/416") shifts a grasp by ½·(1 − 1/s) camera pixels.

use serde::{Deserialize, Serialize};

use super::GeometryError;
use crate::grasp::GraspRect;

/// Side of the VCoT-Grasp working image.
pub const WORKING_SIZE: u32 = 416;

/// Which square of the camera frame becomes the working image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum RoiSpec {
    /// The VCoT demo's crop: (0, 0, m, m) with m = min(width, height).
    #[default]
    TopLeft,
    /// The centred square of side min(width, height).
    Centred,
    /// An explicit square: top-left corner (x, y) and side, in camera pixels.
    Explicit { x: u32, y: u32, side: u32 },
}

/// Parses `x,y,w,h,theta_deg` (the CLI form of a grasp rectangle, px and degrees).
pub fn parse_grasp_csv(s: &str) -> Result<GraspRect, GeometryError> {
    let v = super::frames::parse_floats(s, 5, "grasp x,y,w,h,theta (px, deg)")?;
    Ok(GraspRect::new(v[0], v[1], v[2], v[3], v[4]))
}

/// The mapping between a camera frame and the square working image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorkingImageMap {
    /// Top-left corner of the square ROI in camera pixels.
    pub x0: u32,
    pub y0: u32,
    /// Side of the ROI in camera pixels.
    pub side: u32,
    /// Side of the working image (416).
    pub working: u32,
}

impl WorkingImageMap {
    /// Builds the map for a camera of `width × height`; errors if the ROI leaves the frame.
    pub fn new(roi: RoiSpec, width: u32, height: u32, working: u32) -> Result<Self, GeometryError> {
        if width == 0 || height == 0 || working == 0 {
            return Err(GeometryError::BadArgument(format!(
                "empty image size {width}×{height} or working size {working}"
            )));
        }
        let m = width.min(height);
        let (x0, y0, side) = match roi {
            RoiSpec::TopLeft => (0, 0, m),
            RoiSpec::Centred => ((width - m) / 2, (height - m) / 2, m),
            RoiSpec::Explicit { x, y, side } => (x, y, side),
        };
        if side == 0 || x0 as u64 + side as u64 > width as u64 || y0 as u64 + side as u64 > height as u64 {
            return Err(GeometryError::BadArgument(format!(
                "region of interest x={x0} y={y0} side={side} does not fit in the {width}×{height} camera frame"
            )));
        }
        Ok(WorkingImageMap { x0, y0, side, working })
    }

    /// Working pixels per camera pixel.
    pub fn scale(&self) -> f64 {
        self.working as f64 / self.side as f64
    }

    /// Camera pixel → working pixel.
    pub fn camera_to_working(&self, u: f64, v: f64) -> (f64, f64) {
        let s = self.scale();
        ((u - self.x0 as f64 + 0.5) * s - 0.5, (v - self.y0 as f64 + 0.5) * s - 0.5)
    }

    /// Working pixel → camera pixel (exact inverse of [`Self::camera_to_working`]).
    pub fn working_to_camera(&self, x: f64, y: f64) -> (f64, f64) {
        let s = self.scale();
        ((x + 0.5) / s - 0.5 + self.x0 as f64, (y + 0.5) / s - 0.5 + self.y0 as f64)
    }

    /// A working-image grasp → the same grasp in camera pixels. The scale is isotropic,
    /// so θ is unchanged and lengths scale by 1/s.
    pub fn grasp_to_camera(&self, g: &GraspRect) -> GraspRect {
        let (x, y) = self.working_to_camera(g.x, g.y);
        let s = self.scale();
        GraspRect { x, y, w: g.w / s, h: g.h / s, theta_deg: g.theta_deg }
    }

    /// A camera-pixel grasp → working-image pixels.
    pub fn grasp_to_working(&self, g: &GraspRect) -> GraspRect {
        let (x, y) = self.camera_to_working(g.x, g.y);
        let s = self.scale();
        GraspRect { x, y, w: g.w * s, h: g.h * s, theta_deg: g.theta_deg }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_the_demo_top_left_crop() {
        let m = WorkingImageMap::new(RoiSpec::default(), 1280, 720, WORKING_SIZE).unwrap();
        assert_eq!((m.x0, m.y0, m.side), (0, 0, 720));
        let c = WorkingImageMap::new(RoiSpec::Centred, 1280, 720, WORKING_SIZE).unwrap();
        assert_eq!((c.x0, c.y0, c.side), (280, 0, 720));
    }

    #[test]
    fn pixel_areas_map_onto_pixel_areas() {
        let m = WorkingImageMap::new(RoiSpec::TopLeft, 832, 832, 416).unwrap();
        // Two camera pixels per working pixel: working pixel 0 is the centre of camera pixels 0 and 1.
        assert_eq!(m.working_to_camera(0.0, 0.0), (0.5, 0.5));
        // The outer edges coincide: −½ maps to −½ and 415.5 to 831.5.
        assert_eq!(m.working_to_camera(-0.5, 415.5), (-0.5, 831.5));
    }

    #[test]
    fn exact_inverse() {
        let m = WorkingImageMap::new(RoiSpec::Explicit { x: 100, y: 37, side: 613 }, 1280, 720, 416).unwrap();
        for &(u, v) in &[(100.0, 37.0), (400.25, 500.5), (712.9, 649.99)] {
            let (x, y) = m.camera_to_working(u, v);
            let (u2, v2) = m.working_to_camera(x, y);
            assert!((u - u2).abs() < 1e-12 && (v - v2).abs() < 1e-12);
        }
        let g = GraspRect { x: 208.0, y: 100.0, w: 40.0, h: 12.0, theta_deg: 30.0 };
        let back = m.grasp_to_working(&m.grasp_to_camera(&g));
        assert!((back.x - g.x).abs() < 1e-12 && (back.w - g.w).abs() < 1e-12 && back.theta_deg == 30.0);
    }

    #[test]
    fn roi_outside_frame_is_refused() {
        let e = WorkingImageMap::new(RoiSpec::Explicit { x: 900, y: 0, side: 500 }, 1280, 720, 416).unwrap_err();
        assert!(e.to_string().contains("does not fit"), "{e}");
    }
}
