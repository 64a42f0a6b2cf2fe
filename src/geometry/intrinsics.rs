//! Camera intrinsics: the OpenCV "plumb-bob" model (k1 k2 p1 p2 k3), read from a ROS
//! `camera_info` YAML or an OpenCV FileStorage YAML, with projection and a converged
//! iterative undistortion.

use std::path::Path;

use nalgebra::{Matrix2, Vector2, Vector3};
use serde_yaml::Value;

use super::GeometryError;

/// Plumb-bob distortion coefficients (OpenCV order k1, k2, p1, p2, k3).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Distortion {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub k3: f64,
}

impl Distortion {
    /// No distortion.
    pub fn none() -> Self {
        Self::default()
    }
    /// True when every coefficient is zero (projection is then a plain pinhole).
    pub fn is_zero(&self) -> bool {
        [self.k1, self.k2, self.p1, self.p2, self.k3].iter().all(|v| *v == 0.0)
    }
}

/// Which file format the intrinsics came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IntrinsicsFormat {
    RosCameraInfo,
    OpenCvFileStorage,
}

/// When to stop the iterative undistortion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UndistortCriteria {
    /// Most Newton steps before giving up.
    pub max_iter: u32,
    /// Converged when re-distorting the estimate lands within this many pixels of the input.
    pub tol_px: f64,
}

impl Default for UndistortCriteria {
    fn default() -> Self {
        UndistortCriteria { max_iter: 50, tol_px: 1e-9 }
    }
}

/// Pinhole + plumb-bob intrinsics for one image size.
#[derive(Debug, Clone, PartialEq)]
pub struct Intrinsics {
    /// Image size the calibration belongs to.
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Camera-matrix skew K[0][1] (almost always 0).
    pub skew: f64,
    pub dist: Distortion,
}

impl Intrinsics {
    /// Checks that the numbers describe a usable camera.
    pub fn validate(&self) -> Result<(), GeometryError> {
        let bad = |m: String| Err(GeometryError::BadIntrinsics(m));
        if self.width == 0 || self.height == 0 {
            return bad(format!("image size {}×{} is empty", self.width, self.height));
        }
        let all = [
            self.fx,
            self.fy,
            self.cx,
            self.cy,
            self.skew,
            self.dist.k1,
            self.dist.k2,
            self.dist.p1,
            self.dist.p2,
            self.dist.k3,
        ];
        if all.iter().any(|v| !v.is_finite()) {
            return bad("a camera-matrix or distortion value is not finite".into());
        }
        if self.fx <= 0.0 || self.fy <= 0.0 {
            return bad(format!("focal lengths must be positive, got fx = {}, fy = {}", self.fx, self.fy));
        }
        Ok(())
    }

    /// Errors unless the file's image size is the size the camera negotiated: intrinsics
    /// calibrated at another resolution would put every grasp in the wrong place.
    pub fn check_size(&self, cam_width: u32, cam_height: u32) -> Result<(), GeometryError> {
        if (self.width, self.height) != (cam_width, cam_height) {
            return Err(GeometryError::SizeMismatch {
                file_width: self.width,
                file_height: self.height,
                cam_width,
                cam_height,
            });
        }
        Ok(())
    }

    /// Applies the distortion model to normalised coordinates (x′, y′) → (x″, y″).
    pub fn distort_normalized(&self, xy: Vector2<f64>) -> Vector2<f64> {
        let Distortion { k1, k2, p1, p2, k3 } = self.dist;
        let (x, y) = (xy.x, xy.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        Vector2::new(
            x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        )
    }

    /// Jacobian of [`Self::distort_normalized`].
    fn distort_jacobian(&self, xy: Vector2<f64>) -> Matrix2<f64> {
        let Distortion { k1, k2, p1, p2, k3 } = self.dist;
        let (x, y) = (xy.x, xy.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        // d(radial)/d(r2)
        let dr = k1 + 2.0 * k2 * r2 + 3.0 * k3 * r2 * r2;
        let dxdx = radial + x * dr * 2.0 * x + 2.0 * p1 * y + p2 * 6.0 * x;
        let dxdy = x * dr * 2.0 * y + 2.0 * p1 * x + p2 * 2.0 * y;
        let dydx = y * dr * 2.0 * x + p1 * 2.0 * x + 2.0 * p2 * y;
        let dydy = radial + y * dr * 2.0 * y + p1 * 6.0 * y + 2.0 * p2 * x;
        Matrix2::new(dxdx, dxdy, dydx, dydy)
    }

    /// Normalised distorted coordinates → pixel.
    fn to_pixel(&self, d: Vector2<f64>) -> Vector2<f64> {
        Vector2::new(self.fx * d.x + self.skew * d.y + self.cx, self.fy * d.y + self.cy)
    }

    /// Projects a point in the camera optical frame (metres) to a pixel (OpenCV model).
    /// Returns `None` for a point at or behind the camera.
    pub fn project(&self, p_cam: &Vector3<f64>) -> Option<Vector2<f64>> {
        if p_cam.z <= 0.0 {
            return None;
        }
        let n = Vector2::new(p_cam.x / p_cam.z, p_cam.y / p_cam.z);
        Some(self.to_pixel(self.distort_normalized(n)))
    }

    /// Inverts the distortion model: pixel → undistorted normalised (x′, y′), so that the
    /// viewing ray is (x′, y′, 1). Damped Newton iterations until re-distorting lands
    /// within `crit.tol_px` of the pixel; an error if that does not happen within
    /// `crit.max_iter` steps (OpenCV's default of 5 fixed-point steps can leave mm errors
    /// near the edge of a wide lens).
    pub fn undistort(&self, px: Vector2<f64>, crit: &UndistortCriteria) -> Result<Vector2<f64>, GeometryError> {
        if !px.x.is_finite() || !px.y.is_finite() {
            return Err(GeometryError::BadArgument(format!("pixel ({}, {}) is not finite", px.x, px.y)));
        }
        // Distorted normalised target.
        let yd = (px.y - self.cy) / self.fy;
        let xd = (px.x - self.cx - self.skew * yd) / self.fx;
        let target = Vector2::new(xd, yd);
        if self.dist.is_zero() {
            return Ok(target);
        }
        let scale = self.fx.min(self.fy); // pixels per normalised unit (for the tolerance)
        let mut x = target;
        let mut err = (self.distort_normalized(x) - target).norm() * scale;
        for _ in 0..crit.max_iter {
            if err <= crit.tol_px {
                return self.check_invertible(x, px);
            }
            let j = self.distort_jacobian(x);
            let r = self.distort_normalized(x) - target;
            let Some(jinv) = j.try_inverse() else { break };
            let step = jinv * r;
            // Halve the step until the residual falls: plain Newton can overshoot on
            // strong barrel distortion.
            let mut t = 1.0;
            loop {
                let cand = x - step * t;
                let e = (self.distort_normalized(cand) - target).norm() * scale;
                if e < err || t < 1e-6 {
                    x = cand;
                    err = e;
                    break;
                }
                t *= 0.5;
            }
        }
        if err <= crit.tol_px {
            return self.check_invertible(x, px);
        }
        Err(GeometryError::UndistortNotConverged { u: px.x, v: px.y, iterations: crit.max_iter, residual_px: err })
    }

    /// A root past the fold of a strong barrel model (where the distorted radius turns
    /// back) also re-distorts onto the pixel but is not where the light came from.
    fn check_invertible(&self, x: Vector2<f64>, px: Vector2<f64>) -> Result<Vector2<f64>, GeometryError> {
        let r2 = x.norm_squared();
        let radial = 1.0 + r2 * (self.dist.k1 + r2 * (self.dist.k2 + r2 * self.dist.k3));
        if radial <= 0.0 || self.distort_jacobian(x).determinant() <= 0.0 {
            return Err(GeometryError::UndistortOutsideModel { u: px.x, v: px.y });
        }
        Ok(x)
    }

    /// Loads a ROS `camera_info` YAML or an OpenCV FileStorage YAML (detected from the
    /// content: a `%YAML:1.0` header or `!!opencv-matrix` tags mean OpenCV).
    pub fn load(path: &Path) -> Result<(Self, IntrinsicsFormat), GeometryError> {
        let text = std::fs::read_to_string(path).map_err(|e| GeometryError::Io { path: path.to_owned(), source: e })?;
        Self::parse(&text).map_err(|e| match e {
            GeometryError::BadIntrinsics(m) => GeometryError::IntrinsicsFile { path: path.to_owned(), message: m },
            other => other,
        })
    }

    /// Parses the text of an intrinsics file (see [`Self::load`]).
    pub fn parse(text: &str) -> Result<(Self, IntrinsicsFormat), GeometryError> {
        let bad = |m: String| GeometryError::BadIntrinsics(m);
        let is_opencv = text.trim_start().starts_with("%YAML:") || text.contains("!!opencv-matrix");
        let cleaned = if is_opencv { preprocess_opencv(text) } else { text.to_owned() };
        let doc: Value = serde_yaml::from_str(&cleaned).map_err(|e| bad(format!("not valid YAML: {e}")))?;
        let map = doc.as_mapping().ok_or_else(|| bad("top level is not a key: value mapping".into()))?;
        let format = if is_opencv { IntrinsicsFormat::OpenCvFileStorage } else { IntrinsicsFormat::RosCameraInfo };

        let width = find_uint(map, &["image_width", "width", "image_w"])?;
        let height = find_uint(map, &["image_height", "height", "image_h"])?;
        let (width, height) = match (width, height) {
            (Some(w), Some(h)) => (w, h),
            _ => match find_key(map, &["image_size", "imageSize", "resolution"]) {
                Some(v) => {
                    let s = numbers(v).map_err(|m| bad(format!("image_size: {m}")))?;
                    if s.len() != 2 || s.iter().any(|x| *x < 1.0 || x.fract() != 0.0) {
                        return Err(bad(format!("image_size must be [width, height], got {s:?}")));
                    }
                    (s[0] as u32, s[1] as u32)
                }
                None => {
                    return Err(bad(
                        "no image size: expected image_width and image_height (or width/height, image_size)".into(),
                    ))
                }
            },
        };

        let kv = find_key(map, &["camera_matrix", "K", "k", "cameraMatrix", "Camera_Matrix", "intrinsic_matrix"])
            .ok_or_else(|| bad("no camera matrix: expected camera_matrix (ROS/OpenCV) or K".into()))?;
        let k = numbers(kv).map_err(|m| bad(format!("camera matrix: {m}")))?;
        if k.len() != 9 {
            return Err(bad(format!("camera matrix must have 9 entries (3×3), got {}", k.len())));
        }
        if k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || (k[8] - 1.0).abs() > 1e-12 {
            return Err(bad(format!("camera matrix {k:?} is not of the form [fx s cx; 0 fy cy; 0 0 1]")));
        }

        if let Some(model) = find_key(map, &["distortion_model"]).and_then(Value::as_str) {
            if model != "plumb_bob" && model != "rational_polynomial" {
                return Err(bad(format!(
                    "distortion_model {model:?} is not supported; graspd implements plumb_bob (k1 k2 p1 p2 k3)"
                )));
            }
        }
        let d = match find_key(
            map,
            &["distortion_coefficients", "D", "d", "distCoeffs", "dist_coeffs", "Distortion_Coefficients"],
        ) {
            Some(v) => numbers(v).map_err(|m| bad(format!("distortion coefficients: {m}")))?,
            None => {
                return Err(bad(
                    "no distortion coefficients: expected distortion_coefficients or D (use [0,0,0,0,0] for none)"
                        .into(),
                ))
            }
        };
        let dist = match d.len() {
            0 => Distortion::none(),
            4 | 5 | 8 | 12 | 14 => {
                if d.iter().skip(5).any(|v| *v != 0.0) {
                    return Err(bad(format!(
                        "distortion has {} coefficients with non-zero terms beyond k3 ({:?}); only plumb-bob k1 k2 p1 p2 k3 is supported",
                        d.len(),
                        &d[5..]
                    )));
                }
                Distortion { k1: d[0], k2: d[1], p1: d[2], p2: d[3], k3: d.get(4).copied().unwrap_or(0.0) }
            }
            n => return Err(bad(format!("distortion must have 4, 5, 8, 12 or 14 coefficients, got {n}"))),
        };
        let intr = Intrinsics { width, height, fx: k[0], fy: k[4], cx: k[2], cy: k[5], skew: k[1], dist };
        intr.validate()?;
        Ok((intr, format))
    }
}

/// Makes an OpenCV FileStorage file plain YAML: drops the non-standard `%YAML:1.0`
/// directive (serde_yaml only knows `%YAML 1.x`) and the `!!opencv-matrix` tags, whose
/// mappings (rows, cols, dt, data) are then read as ordinary mappings.
fn preprocess_opencv(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for line in text.lines() {
        if line.trim_start().starts_with("%YAML") {
            continue;
        }
        out.push_str(&line.replace("!!opencv-matrix", "").replace("!!opencv-nd-matrix", ""));
        out.push('\n');
    }
    out
}

fn find_key<'a>(map: &'a serde_yaml::Mapping, names: &[&str]) -> Option<&'a Value> {
    // Exact names first (K vs k matter between ROS 1 and 2 only in case), then case-insensitive.
    for n in names {
        if let Some(v) = map.get(*n) {
            return Some(v);
        }
    }
    map.iter().find_map(|(k, v)| {
        let k = k.as_str()?;
        names.iter().any(|n| n.eq_ignore_ascii_case(k)).then_some(v)
    })
}

fn find_uint(map: &serde_yaml::Mapping, names: &[&str]) -> Result<Option<u32>, GeometryError> {
    match find_key(map, names) {
        None => Ok(None),
        Some(v) => match v.as_u64() {
            Some(n) if n > 0 && n <= u32::MAX as u64 => Ok(Some(n as u32)),
            _ => Err(GeometryError::BadIntrinsics(format!("{} must be a positive integer, got {v:?}", names[0]))),
        },
    }
}

/// A matrix value as a flat list: a plain sequence, or a mapping with `data` (ROS and
/// OpenCV both use rows/cols/data); rows × cols is checked against the data length.
fn numbers(v: &Value) -> Result<Vec<f64>, String> {
    let seq = match v {
        Value::Sequence(s) => s,
        Value::Mapping(m) => {
            let data = m.get("data").ok_or("matrix mapping has no `data` list")?;
            let s = data.as_sequence().ok_or("`data` is not a list")?;
            let dim = |k: &str| m.get(k).and_then(Value::as_u64);
            if let (Some(r), Some(c)) = (dim("rows"), dim("cols")) {
                // Checked: rows and cols come from the file (the fuzzer found the overflow).
                if r.checked_mul(c) != Some(s.len() as u64) {
                    return Err(format!("rows × cols = {r} × {c} but data has {} entries", s.len()));
                }
            }
            s
        }
        Value::Tagged(t) => return numbers(&t.value),
        other => return Err(format!("expected a list of numbers, got {other:?}")),
    };
    seq.iter()
        .map(|x| match x.as_f64() {
            Some(f) if f.is_finite() => Ok(f),
            _ => Err(format!("{x:?} is not a finite number")),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam(dist: Distortion) -> Intrinsics {
        Intrinsics { width: 1280, height: 720, fx: 910.0, fy: 905.0, cx: 641.3, cy: 362.7, skew: 0.0, dist }
    }

    #[test]
    fn undistort_inverts_projection_everywhere() {
        let c = cam(Distortion { k1: 0.12, k2: -0.25, p1: 0.001, p2: -0.0007, k3: 0.1 });
        for u in (0..1280).step_by(80) {
            for v in (0..720).step_by(60) {
                let n = c.undistort(Vector2::new(u as f64, v as f64), &UndistortCriteria::default()).unwrap();
                let back = c.project(&Vector3::new(n.x, n.y, 1.0)).unwrap();
                assert!((back - Vector2::new(u as f64, v as f64)).norm() < 1e-8, "({u},{v}) -> {back}");
            }
        }
    }

    #[test]
    fn undistort_strong_barrel_near_edge() {
        // k1 = −0.35: a strong wide-angle barrel, near the image edge.
        let c = cam(Distortion { k1: -0.35, k2: 0.1, ..Default::default() });
        let px = Vector2::new(1250.0, 700.0);
        let n = c.undistort(px, &UndistortCriteria::default()).unwrap();
        assert!((c.project(&Vector3::new(n.x, n.y, 1.0)).unwrap() - px).norm() < 1e-9);
    }

    #[test]
    fn undistort_reports_non_convergence() {
        let c = cam(Distortion { k1: -0.35, k2: 0.1, ..Default::default() });
        let err =
            c.undistort(Vector2::new(1250.0, 700.0), &UndistortCriteria { max_iter: 1, tol_px: 1e-12 }).unwrap_err();
        assert!(matches!(err, GeometryError::UndistortNotConverged { .. }), "{err}");
        // A pixel outside the model's invertible range (past the fold of the barrel) never converges.
        let c = cam(Distortion { k1: -1.5, ..Default::default() });
        let e = c.undistort(Vector2::new(5000.0, 5000.0), &UndistortCriteria::default()).unwrap_err();
        assert!(matches!(e, GeometryError::UndistortOutsideModel { .. }), "{e}");
    }

    #[test]
    fn ros_camera_info() {
        let text = "image_width: 640\nimage_height: 480\ncamera_name: cam\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: [600.5, 0, 320.1, 0, 601.5, 240.2, 0, 0, 1]\n\
                    distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0.1, -0.2, 0.001, 0.002, 0.05]\n";
        let (i, f) = Intrinsics::parse(text).unwrap();
        assert_eq!(f, IntrinsicsFormat::RosCameraInfo);
        assert_eq!((i.width, i.height, i.fx, i.fy, i.cx, i.cy), (640, 480, 600.5, 601.5, 320.1, 240.2));
        assert_eq!(i.dist, Distortion { k1: 0.1, k2: -0.2, p1: 0.001, p2: 0.002, k3: 0.05 });
    }

    #[test]
    fn opencv_file_storage() {
        let text = "%YAML:1.0\n---\nimage_width: 1280\nimage_height: 720\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 9.1e+02, 0., 6.4e+02, 0.,\n       9.0e+02, 3.6e+02, 0., 0., 1. ]\n\
                    distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 4\n   dt: d\n   data: [ -0.1, 0.01, 0., 0. ]\n";
        let (i, f) = Intrinsics::parse(text).unwrap();
        assert_eq!(f, IntrinsicsFormat::OpenCvFileStorage);
        assert_eq!((i.width, i.height, i.fx, i.fy, i.cx, i.cy), (1280, 720, 910.0, 900.0, 640.0, 360.0));
        assert_eq!(i.dist.k1, -0.1);
        assert_eq!(i.dist.k3, 0.0);
    }

    #[test]
    fn ros_message_dumps() {
        // `ros2 topic echo --once /camera_info` (lower-case k, d) and ROS 1 (K, D).
        let ros2 = "header: {frame_id: cam}\nheight: 480\nwidth: 640\ndistortion_model: plumb_bob\nd: [0.1, -0.2, 0.0, 0.0, 0.0]\n\
                    k: [600.0, 0.0, 320.0, 0.0, 600.0, 240.0, 0.0, 0.0, 1.0]\nr: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nbinning_x: 0\n";
        let (i, f) = Intrinsics::parse(ros2).unwrap();
        assert_eq!(f, IntrinsicsFormat::RosCameraInfo);
        assert_eq!((i.width, i.height, i.fx, i.cx, i.dist.k1), (640, 480, 600.0, 320.0, 0.1));
        let ros1 = "height: 480\nwidth: 640\ndistortion_model: plumb_bob\nD: [0.1, -0.2, 0.0, 0.0]\nK: [600.0, 0.0, 320.0, 0.0, 600.0, 240.0, 0.0, 0.0, 1.0]\n";
        assert_eq!(Intrinsics::parse(ros1).unwrap().0, i);
    }

    #[test]
    fn bad_files_say_what_is_wrong() {
        let e =
            Intrinsics::parse("image_width: 640\nimage_height: 480\ncamera_matrix: [1,0,0,0,1,0,0,0,1]\n").unwrap_err();
        assert!(e.to_string().contains("distortion"), "{e}");
        let e = Intrinsics::parse(
            "image_width: 640\nimage_height: 480\ncamera_matrix: {rows: 3, cols: 3, data: [1,0,0,0,1,0,0,0]}\nD: []\n",
        )
        .unwrap_err();
        assert!(e.to_string().contains("rows × cols"), "{e}");
        let e =
            Intrinsics::parse("image_width: 640\nimage_height: 480\nK: [1,0,0,0,1,0,0,0,1]\nD: [0,0,0,0,0,0.5,0,0]\n")
                .unwrap_err();
        assert!(e.to_string().contains("beyond k3"), "{e}");
        let e = Intrinsics::parse("image_width: 640\nimage_height: 480\nK: [-1,0,0,0,1,0,0,0,1]\nD: []\n").unwrap_err();
        assert!(e.to_string().contains("positive"), "{e}");
        let e = Intrinsics::parse(
            "width: 640\nheight: 480\ndistortion_model: equidistant\nK: [1,0,0,0,1,0,0,0,1]\nD: [0,0,0,0]\n",
        )
        .unwrap_err();
        assert!(e.to_string().contains("equidistant"), "{e}");
        assert!(Intrinsics::parse(": : :\n  - [").is_err());
    }

    #[test]
    fn size_mismatch_is_an_error() {
        let c = cam(Distortion::none());
        assert!(c.check_size(1280, 720).is_ok());
        let e = c.check_size(640, 480).unwrap_err();
        assert!(e.to_string().contains("1280×720") && e.to_string().contains("640×480"), "{e}");
    }

    /// Found by tests/fuzz.rs: rows × cols of a matrix overflowed (a panic in debug builds).
    #[test]
    fn huge_matrix_dimensions_are_an_error_not_an_overflow() {
        let text = "image_width: 640\nimage_height: 480\ncamera_matrix:\n  rows: 18446744073709551615\n  cols: 3\n  data: [600, 0, 320, 0, 600, 240, 0, 0, 1]\n";
        let e = Intrinsics::parse(text).unwrap_err().to_string();
        assert!(e.contains("rows × cols"), "{e}");
    }
}
