//! Test helpers: a tag rendered into a camera image at a known pose, and
//! [`FakeTagCamera`], a `FrameSource` that renders it as seen from an eye-in-hand camera
//! on the arm's current pose. Public so that integration tests can use them.
//!
//! Each pixel is supersampled: the ray through each sub-sample (undistorted, so the
//! image carries the lens distortion of the intrinsics) is intersected with the target
//! plane and the tag pattern looked up (nearest module). Integer pixel coordinates are
//! pixel centres, as in OpenCV.

use std::time::Duration;

use image::{GrayImage, Luma};
use nalgebra::{Vector2, Vector3};

use super::apriltag::TagBits;
use crate::camera::{CameraError, Frame, FrameSource, FrameStats, StreamFormat};
use crate::geometry::frames::{Base, Camera, Pose, Target, Tool};
use crate::geometry::intrinsics::{Intrinsics, UndistortCriteria};

/// How the tag is printed and the image made.
#[derive(Debug, Clone)]
pub struct TagScene {
    pub bits: TagBits,
    /// Side of the black square, metres.
    pub tag_size_m: f64,
    /// White margin around the black square, in modules (the tag image's own 1 included).
    pub quiet_zone_modules: f64,
    /// Grey level outside the card.
    pub background: u8,
    /// Sub-samples per pixel side.
    pub supersample: u32,
    /// Additive Gaussian noise σ in grey levels (deterministic for a seed).
    pub noise_sigma: f64,
    pub seed: u64,
}

impl TagScene {
    pub fn new(bits: TagBits, tag_size_m: f64) -> Self {
        TagScene {
            bits,
            tag_size_m,
            quiet_zone_modules: 2.0,
            background: 90,
            supersample: 4,
            noise_sigma: 0.0,
            seed: 1,
        }
    }

    /// Grey level at (X, Y) on the target plane (metres), or None off the card.
    fn sample(&self, x: f64, y: f64) -> Option<u8> {
        let b = &self.bits;
        let q = self.tag_size_m / b.width_at_border as f64;
        let half = b.total_width as f64 / 2.0;
        let (cu, cv) = (x / q + half, y / q + half);
        let lim = b.width_at_border as f64 / 2.0 + self.quiet_zone_modules;
        if (cu - half).abs() > lim || (cv - half).abs() > lim {
            return None;
        }
        if cu >= 0.0 && cv >= 0.0 && cu < b.total_width as f64 && cv < b.total_width as f64 {
            return Some(b.modules[cv as usize * b.total_width as usize + cu as usize]);
        }
        Some(255)
    }
}

/// Renders the tag at `cam_t_target` into a `width × height` image of the intrinsics.
pub fn render_tag(intr: &Intrinsics, cam_t_target: &Pose<Camera, Target>, scene: &TagScene) -> GrayImage {
    let (w, h) = (intr.width, intr.height);
    let mut img = GrayImage::from_pixel(w, h, Luma([scene.background]));
    let target_t_cam = cam_t_target.inverse();
    let origin = target_t_cam.translation();
    let crit = UndistortCriteria::default();
    // Only the card's bounding box (+ margin) needs ray casting.
    let lim = scene.tag_size_m * (0.5 + scene.quiet_zone_modules / scene.bits.width_at_border as f64);
    let corners = [(-lim, -lim), (lim, -lim), (lim, lim), (-lim, lim)];
    let mut bb = (f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
    for (x, y) in corners {
        match intr.project(&(cam_t_target.rotation() * Vector3::new(x, y, 0.0) + cam_t_target.translation())) {
            Some(p) => bb = (bb.0.min(p.x), bb.1.min(p.y), bb.2.max(p.x), bb.3.max(p.y)),
            None => bb = (0.0, 0.0, w as f64, h as f64), // card crosses the camera plane
        }
    }
    // Viewed from behind, the card shows nothing.
    if origin.z < 0.0 {
        let u0 = (bb.0 - 3.0).floor().clamp(0.0, w as f64) as u32;
        let v0 = (bb.1 - 3.0).floor().clamp(0.0, h as f64) as u32;
        let u1 = (bb.2 + 3.0).ceil().clamp(0.0, w as f64) as u32;
        let v1 = (bb.3 + 3.0).ceil().clamp(0.0, h as f64) as u32;
        let n = scene.supersample.max(1);
        let rot = target_t_cam.rotation();
        for v in v0..v1 {
            for u in u0..u1 {
                let mut acc = 0.0;
                for sv in 0..n {
                    for su in 0..n {
                        let pu = u as f64 + (su as f64 + 0.5) / n as f64 - 0.5;
                        let pv = v as f64 + (sv as f64 + 0.5) / n as f64 - 0.5;
                        let val = match intr.undistort(Vector2::new(pu, pv), &crit) {
                            Ok(xy) => {
                                let d = rot * Vector3::new(xy.x, xy.y, 1.0);
                                let s = -origin.z / d.z;
                                if d.z.abs() > 1e-12 && s > 0.0 {
                                    scene.sample(origin.x + s * d.x, origin.y + s * d.y).unwrap_or(scene.background)
                                } else {
                                    scene.background
                                }
                            }
                            Err(_) => scene.background,
                        };
                        acc += val as f64;
                    }
                }
                img.put_pixel(u, v, Luma([(acc / (n * n) as f64).round() as u8]));
            }
        }
    }
    if scene.noise_sigma > 0.0 {
        let mut rng = Lcg(scene.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
        for p in img.pixels_mut() {
            let v = p.0[0] as f64 + rng.gauss() * scene.noise_sigma;
            p.0[0] = v.round().clamp(0.0, 255.0) as u8;
        }
    }
    img
}

/// Small deterministic generator (tests must not depend on a random crate's stream).
struct Lcg(u64);
impl Lcg {
    fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }
    fn gauss(&mut self) -> f64 {
        let (a, b) = (self.uniform(), self.uniform());
        (-2.0 * a.ln()).sqrt() * (2.0 * std::f64::consts::PI * b).cos()
    }
}

/// The current tool pose, as the simulated arm holds it.
pub type ToolPoseFn = Box<dyn FnMut() -> Result<Pose<Base, Tool>, String> + Send>;

/// An eye-in-hand camera looking at a tag fixed in the base frame: each `latest()` call
/// renders the tag from camera = tool · tool_T_camera at the tool pose `tool_pose`
/// returns now. Timestamps are CLOCK_MONOTONIC at render time, like a UVC camera's.
pub struct FakeTagCamera {
    intr: Intrinsics,
    scene: TagScene,
    base_t_target: Pose<Base, Target>,
    tool_t_camera: Pose<Tool, Camera>,
    tool_pose: ToolPoseFn,
    /// Render a blank image (no tag) for these frame numbers (0-based).
    pub blank_frames: Vec<u64>,
    frame: Frame,
    stats: FrameStats,
}

impl FakeTagCamera {
    pub fn new(
        intr: Intrinsics,
        scene: TagScene,
        base_t_target: Pose<Base, Target>,
        tool_t_camera: Pose<Tool, Camera>,
        tool_pose: ToolPoseFn,
    ) -> Self {
        let frame = Frame::empty();
        FakeTagCamera {
            intr,
            scene,
            base_t_target,
            tool_t_camera,
            tool_pose,
            blank_frames: Vec::new(),
            frame,
            stats: FrameStats::default(),
        }
    }
}

impl FrameSource for FakeTagCamera {
    fn latest(&mut self, _timeout: Duration) -> Result<&Frame, CameraError> {
        let n = self.stats.captured;
        self.stats.captured += 1;
        let base_t_tool =
            (self.tool_pose)().map_err(|reason| CameraError::Stopped { device: "fake:tag".into(), reason })?;
        let cam_t_target = (base_t_tool * self.tool_t_camera).inverse() * self.base_t_target;
        let grey = if self.blank_frames.contains(&n) {
            GrayImage::from_pixel(self.intr.width, self.intr.height, Luma([self.scene.background]))
        } else {
            render_tag(&self.intr, &cam_t_target, &self.scene)
        };
        let rgb = image::RgbImage::from_fn(grey.width(), grey.height(), |x, y| {
            let g = grey.get_pixel(x, y).0[0];
            image::Rgb([g, g, g])
        });
        self.stats.delivered += 1;
        self.frame = Frame::rendered(rgb, n as u32, self.stats.delivered);
        Ok(&self.frame)
    }
    fn stats(&self) -> FrameStats {
        self.stats
    }
    fn format(&self) -> StreamFormat {
        StreamFormat::rgb(self.intr.width, self.intr.height, 30.0)
    }
    fn describe(&self) -> String {
        "fake:tag-camera".into()
    }
}
