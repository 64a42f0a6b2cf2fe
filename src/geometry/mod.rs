//! Stage 3: pixel grasp → base-frame arm pose (intrinsics, hand-eye calibration).
//!
//! * [`frames`]: typed poses `Pose<To, From>` and the one Kortex-units conversion.
//! * [`intrinsics`]: ROS / OpenCV camera files, projection, converged undistortion.
//! * [`working`]: camera frame ↔ 416×416 working image.
//! * [`grasp`]: pixel grasp → top-down `GraspPose` (and the `pixel-to-pose` command).
//! * [`extrinsics`]: the hand-eye result file.
//! * [`handeye`]: AX = XB solvers and the `calibrate solve` command.
//!
//! Conventions (OpenCV's, docs/sources.md): `A_T_B` maps B coordinates into A; metres and
//! radians inside, degrees only in [`KortexPose`].

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::grasp::GraspRect;
use nalgebra::Vector2;

pub mod extrinsics;
pub mod frames;
pub mod grasp;
pub mod handeye;
pub mod intrinsics;
pub mod working;

pub use extrinsics::{load_extrinsics, Extrinsics, ExtrinsicsFile, HandEyeSetup, SampleResidual};
pub use frames::{Base, Camera, Frame, Gripper, KortexPose, Point, Pose, Table, Target, Tool};
pub use grasp::{camera_pose, pixel_to_pose, pixel_to_pose_cli, GraspPose, PixelToPoseOptions, PixelToPoseReport};
pub use handeye::{solve_from_files, solve_hand_eye, HandEyeMethod, HandEyeReport, HandEyeSample, HandEyeSolution};
pub use intrinsics::{Distortion, Intrinsics, IntrinsicsFormat, UndistortCriteria};
pub use working::{parse_grasp_csv, RoiSpec, WorkingImageMap, WORKING_SIZE};

/// Everything that can go wrong in this module.
#[derive(Debug, thiserror::Error)]
pub enum GeometryError {
    #[error("cannot read {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("intrinsics file {path}: {message}")]
    IntrinsicsFile { path: PathBuf, message: String },
    #[error("intrinsics: {0}")]
    BadIntrinsics(String),
    #[error(
        "intrinsics were calibrated at {file_width}×{file_height} but the camera negotiated {cam_width}×{cam_height}; \
         recalibrate at this size or configure the camera for {file_width}×{file_height}"
    )]
    SizeMismatch { file_width: u32, file_height: u32, cam_width: u32, cam_height: u32 },
    #[error("extrinsics file {path}: {message}")]
    ExtrinsicsFile { path: PathBuf, message: String },
    #[error("hand-eye samples file {path}: {message}")]
    SamplesFile { path: PathBuf, message: String },
    #[error("not a rigid transform: {0}")]
    BadTransform(String),
    #[error("{0}")]
    BadArgument(String),
    #[error(
        "undistorting pixel ({u:.2}, {v:.2}) did not converge in {iterations} iterations (residual {residual_px:.3e} px); \
         the pixel may lie outside the range where the distortion model is invertible"
    )]
    UndistortNotConverged { u: f64, v: f64, iterations: u32, residual_px: f64 },
    #[error(
        "pixel ({u:.1}, {v:.1}) lies outside the range where the distortion model is invertible \
         (past the fold of the radial model); the calibration does not cover this part of the image"
    )]
    UndistortOutsideModel { u: f64, v: f64 },
    #[error(
        "the ray through pixel ({u:.1}, {v:.1}) meets the table at {elevation_deg:.2}° (minimum {min_deg:.1}°): \
         nearly parallel to the table, a pixel of error would slide the grasp far along it"
    )]
    RayNearlyParallel { u: f64, v: f64, elevation_deg: f64, min_deg: f64 },
    #[error("the plane z = {plane_z:.3} m lies behind the camera for pixel ({u:.1}, {v:.1}); check the extrinsics and table height")]
    PlaneBehindCamera { u: f64, v: f64, plane_z: f64 },
    #[error("eye-in-hand needs the arm's pose at capture time (--arm-pose x,y,z,theta_x,theta_y,theta_z)")]
    MissingArmPose,
    #[error(
        "grasp depth {depth_m} m below a top surface {object_height_m} m above the table would put the fingertips \
         into the table"
    )]
    GraspBelowTable { depth_m: f64, object_height_m: f64 },
    #[error("the extrinsics file is {file:?} but [geometry] mode is {settings:?}")]
    ModeMismatch { file: HandEyeSetup, settings: HandEyeSetup },
    #[error("hand-eye calibration: {0}")]
    HandEyeDegenerate(String),
    #[error("grasp centre ({x:.1}, {y:.1}) lies outside the {width}×{height} camera image: the camera never saw it")]
    GraspOutsideImage { x: f64, y: f64, width: u32, height: u32 },
}

/// `[geometry]` settings.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GeometrySettings {
    /// ROS camera_info or OpenCV FileStorage YAML.
    pub intrinsics_path: PathBuf,
    /// The hand-eye result (written by `graspd calibrate solve`).
    pub extrinsics_path: PathBuf,
    /// Must match the extrinsics file's `setup`.
    pub mode: HandEyeSetup,
    /// Table plane height in the base frame, metres: `[cell] table_z_m`, handed over by
    /// `Config::load` (not a key of `[geometry]`; `geometry.table_z_m` is refused with a
    /// pointer there). The grasp plane is `table_z_m + object_height_m`.
    #[serde(skip)]
    pub table_z_m: f64,
    /// Assumed object top-surface height above the table, metres.
    pub object_height_m: f64,
    /// Fingertips close this far below the top surface, metres.
    pub grasp_depth_m: f64,
    /// Commanded tool frame → grasp point between the fingertips, along tool z, metres.
    pub tcp_offset_m: f64,
    /// Opening direction of the fingers in the tool x–y plane, degrees (0: tool x). The
    /// one finger-axis setting: it goes into the wrist yaw of the tool pose the arm is
    /// sent (it replaced `arm.tool_yaw_offset_deg`).
    pub finger_axis_deg: f64,
    /// Which square of the camera frame is the working image.
    pub roi: RoiSpec,
    /// Side of the working image (VCoT-Grasp: 416).
    pub working_size: u32,
    /// Refuse rays that meet the table at a smaller angle, degrees.
    pub min_ray_elevation_deg: f64,
    pub undistort_max_iter: u32,
    pub undistort_tol_px: f64,
}

impl Default for GeometrySettings {
    fn default() -> Self {
        GeometrySettings {
            intrinsics_path: PathBuf::from("firmware_config/intrinsics.yaml"),
            extrinsics_path: PathBuf::from("firmware_config/extrinsics.yaml"),
            mode: HandEyeSetup::EyeToHand,
            table_z_m: 0.0,
            object_height_m: 0.0,
            grasp_depth_m: 0.0,
            tcp_offset_m: 0.0,
            finger_axis_deg: 0.0,
            roi: RoiSpec::TopLeft,
            working_size: WORKING_SIZE,
            min_ray_elevation_deg: 10.0,
            undistort_max_iter: 50,
            undistort_tol_px: 1e-9,
        }
    }
}

impl GeometrySettings {
    /// (key path relative to `[geometry]`, message) for every invalid field.
    pub fn validate(&self) -> Vec<(String, String)> {
        let mut e = Vec::new();
        let mut push = |k: &str, m: String| e.push((k.to_owned(), m));
        for (k, p) in [("intrinsics_path", &self.intrinsics_path), ("extrinsics_path", &self.extrinsics_path)] {
            if p.as_os_str().is_empty() {
                push(k, "must name a file".into());
            }
        }
        let finite = |v: f64| v.is_finite();
        if !finite(self.object_height_m) || !(0.0..=1.0).contains(&self.object_height_m) {
            push("object_height_m", format!("{} m must be in [0, 1]", self.object_height_m));
        }
        if !finite(self.grasp_depth_m) || self.grasp_depth_m < 0.0 {
            push("grasp_depth_m", format!("{} m must be ≥ 0", self.grasp_depth_m));
        } else if self.grasp_depth_m > self.object_height_m {
            push(
                "grasp_depth_m",
                format!(
                    "{} m is deeper than object_height_m = {} m: the fingertips would hit the table",
                    self.grasp_depth_m, self.object_height_m
                ),
            );
        }
        if !finite(self.tcp_offset_m) || !(-0.5..=0.5).contains(&self.tcp_offset_m) {
            push("tcp_offset_m", format!("{} m must be in [−0.5, 0.5]", self.tcp_offset_m));
        }
        if !finite(self.finger_axis_deg) || self.finger_axis_deg.abs() > 180.0 {
            push("finger_axis_deg", format!("{}° must be in [−180, 180]", self.finger_axis_deg));
        }
        if let RoiSpec::Explicit { side: 0, .. } = self.roi {
            push("roi.explicit.side", "must be > 0".into());
        }
        // The working image is allocated at this size for every frame.
        if !(1..=8192).contains(&self.working_size) {
            push("working_size", format!("{} must be in 1..=8192", self.working_size));
        }
        if let RoiSpec::Explicit { side, .. } = self.roi {
            if side > 8192 {
                push("roi.explicit.side", format!("{side} must be at most 8192 (the largest camera width)"));
            }
        }
        if !finite(self.min_ray_elevation_deg)
            || !(0.0..90.0).contains(&self.min_ray_elevation_deg)
            || self.min_ray_elevation_deg == 0.0
        {
            push("min_ray_elevation_deg", format!("{}° must be in (0, 90)", self.min_ray_elevation_deg));
        }
        if !(1..=10_000).contains(&self.undistort_max_iter) {
            push("undistort_max_iter", format!("{} must be in 1..=10000 (it runs per pixel)", self.undistort_max_iter));
        }
        if !finite(self.undistort_tol_px) || self.undistort_tol_px <= 0.0 || self.undistort_tol_px > 0.1 {
            push("undistort_tol_px", format!("{} px must be in (0, 0.1]", self.undistort_tol_px));
        }
        e
    }

    /// The pixel → pose options these settings describe.
    pub fn options(&self) -> PixelToPoseOptions {
        PixelToPoseOptions {
            table_z_m: self.table_z_m,
            object_height_m: self.object_height_m,
            grasp_depth_m: self.grasp_depth_m,
            tcp_offset_m: self.tcp_offset_m,
            finger_axis_rad: self.finger_axis_deg.to_radians(),
            min_ray_elevation_rad: self.min_ray_elevation_deg.to_radians(),
            undistort: UndistortCriteria { max_iter: self.undistort_max_iter, tol_px: self.undistort_tol_px },
        }
    }
}

/// The loaded geometry of one camera: what the daemon holds to turn a working-image grasp
/// into an arm pose.
#[derive(Debug, Clone)]
pub struct Geometry {
    pub intrinsics: Intrinsics,
    pub extrinsics: Extrinsics,
    pub working: WorkingImageMap,
    pub options: PixelToPoseOptions,
}

/// The gripper's outline along the tool axis (a Robotiq 2F-85 on a Gen3), metres: what a
/// fixed camera can see of the arm ([`Geometry::gripper_in_view`]) and what the simulated
/// camera draws (`sim::world::GripperModel::solids`). Fingers from tip to body, the body's
/// height and half its width across the fingers, the last link's length above it.
pub const GRIPPER_FINGER_M: f64 = 0.065;
pub const GRIPPER_BODY_M: f64 = 0.09;
pub const GRIPPER_HALF_WIDTH_M: f64 = 0.075;
pub const WRIST_LINK_M: f64 = 0.2;

impl Geometry {
    /// Loads both files and checks them against the camera's negotiated size and the mode.
    pub fn load(settings: &GeometrySettings, cam_width: u32, cam_height: u32) -> Result<Self, GeometryError> {
        Self::load_from(settings, &settings.intrinsics_path, &settings.extrinsics_path, cam_width, cam_height)
    }

    /// Like [`Self::load`] with the paths resolved by the caller (e.g. relative to the config file).
    pub fn load_from(
        settings: &GeometrySettings,
        intrinsics: &Path,
        extrinsics: &Path,
        cam_width: u32,
        cam_height: u32,
    ) -> Result<Self, GeometryError> {
        let (intr, _) = Intrinsics::load(intrinsics)?;
        intr.check_size(cam_width, cam_height)?;
        let ext = load_extrinsics(extrinsics)?;
        if ext.setup() != settings.mode {
            return Err(GeometryError::ModeMismatch { file: ext.setup(), settings: settings.mode });
        }
        let working = WorkingImageMap::new(settings.roi, cam_width, cam_height, settings.working_size)?;
        Ok(Geometry { intrinsics: intr, extrinsics: ext, working, options: settings.options() })
    }

    /// A grasp in working-image pixels → a base-frame grasp. `arm_at_capture` is the
    /// tool pose when the frame was exposed (required for eye-in-hand); `current_tool`
    /// picks the nearer of the two equivalent wrist yaws (defaults to `arm_at_capture`).
    pub fn grasp_from_working(
        &self,
        grasp_working: &GraspRect,
        arm_at_capture: Option<&Pose<Base, Tool>>,
        current_tool: Option<&Pose<Base, Tool>>,
    ) -> Result<GraspPose, GeometryError> {
        let g = self.working.grasp_to_camera(grasp_working);
        let base_t_cam = camera_pose(&self.extrinsics, arm_at_capture)?;
        let cur = current_tool.or(arm_at_capture).map(grasp::tool_yaw).unwrap_or(0.0);
        pixel_to_pose(&self.intrinsics, &base_t_cam, &g, &self.options, cur)
    }

    /// Eye-to-hand: where the gripper at `tool` shows in the working image, if it does. The
    /// gripper is taken as a 150 mm square prism from the fingertips 355 mm back along the tool
    /// axis (a 2F-85's fingers and body and a Gen3's last link); the first of its corners and
    /// axis points that projects into the working image is returned, in camera pixels. Points
    /// more than ~56° off the optical axis are skipped: the distortion polynomial folds there.
    /// Always `None` eye-in-hand (the camera rides on the arm).
    pub fn gripper_in_view(&self, tool: &Pose<Base, Tool>) -> Option<Vector2<f64>> {
        const HALF_M: f64 = GRIPPER_HALF_WIDTH_M;
        const BACK_M: [f64; 4] = [
            0.0,
            GRIPPER_FINGER_M,
            GRIPPER_FINGER_M + GRIPPER_BODY_M,
            GRIPPER_FINGER_M + GRIPPER_BODY_M + WRIST_LINK_M,
        ];
        let Extrinsics::EyeToHand { base_t_camera } = &self.extrinsics else { return None };
        let camera_t_base = base_t_camera.inverse();
        let m = &self.working;
        let (x0, y0, side) = (m.x0 as f64, m.y0 as f64, m.side as f64);
        let tip = self.options.tcp_offset_m;
        let offsets = [(0.0, 0.0), (-HALF_M, -HALF_M), (-HALF_M, HALF_M), (HALF_M, -HALF_M), (HALF_M, HALF_M)];
        BACK_M
            .iter()
            .flat_map(|back| offsets.iter().map(move |(dx, dy)| Point::<Tool>::xyz(*dx, *dy, tip - back)))
            .find_map(|p| {
                let c = camera_t_base.transform_point(&tool.transform_point(&p)).p;
                if c.z <= 0.0 || (c.x / c.z).hypot(c.y / c.z) > 1.5 {
                    return None;
                }
                let px = self.intrinsics.project(&c.coords)?;
                (px.x >= x0 && px.x < x0 + side && px.y >= y0 && px.y < y0 + side).then_some(px)
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_gripper_is_in_a_fixed_cameras_view_only_under_it() {
        // 640 x 480, f = 500 px, 0.8 m straight above (0.45, 0) looking down.
        let intrinsics = Intrinsics {
            width: 640,
            height: 480,
            fx: 500.0,
            fy: 500.0,
            cx: 320.0,
            cy: 240.0,
            skew: 0.0,
            dist: Distortion::default(),
        };
        let base_t_camera =
            Pose::from_parts(frames::rot_x(std::f64::consts::PI), nalgebra::Vector3::new(0.45, 0.0, 0.8));
        let g = Geometry {
            intrinsics,
            extrinsics: Extrinsics::EyeToHand { base_t_camera },
            working: WorkingImageMap::new(RoiSpec::Centred, 640, 480, 416).unwrap(),
            options: GeometrySettings::default().options(),
        };
        let over = Pose::top_down(0.45, 0.0, 0.25, 0.0);
        let px = g.gripper_in_view(&over).expect("right under the camera");
        assert!((px - nalgebra::Vector2::new(320.0, 240.0)).norm() < 1.0, "{px}");
        // 0.5 m aside at the table's edge: the corners the camera sees lie outside the working image.
        assert_eq!(g.gripper_in_view(&Pose::top_down(0.45, 0.5, 0.3, 0.0)), None);
        // Behind the camera's plane (above it): never in view.
        assert_eq!(g.gripper_in_view(&Pose::top_down(0.45, 0.0, 1.2, 0.0)), None);
        let wrist = Geometry { extrinsics: Extrinsics::EyeInHand { tool_t_camera: Pose::identity() }, ..g };
        assert_eq!(wrist.gripper_in_view(&over), None);
    }

    #[test]
    fn defaults_validate() {
        assert!(GeometrySettings::default().validate().is_empty());
    }

    #[test]
    fn bad_values_are_named() {
        let s = GeometrySettings {
            grasp_depth_m: 0.02,
            min_ray_elevation_deg: 0.0,
            roi: RoiSpec::Explicit { x: 0, y: 0, side: 0 },
            ..Default::default()
        };
        let keys: Vec<String> = s.validate().into_iter().map(|(k, _)| k).collect();
        assert_eq!(keys, ["grasp_depth_m", "roi.explicit.side", "min_ray_elevation_deg"]);
    }

    #[test]
    fn settings_from_toml() {
        let s: GeometrySettings =
            toml::from_str("mode = \"eye_in_hand\"\nroi = { explicit = { x = 10, y = 0, side = 700 } }\n").unwrap();
        assert_eq!(s.mode, HandEyeSetup::EyeInHand);
        assert_eq!(s.roi, RoiSpec::Explicit { x: 10, y: 0, side: 700 });
        let s: GeometrySettings = toml::from_str("roi = \"centred\"\n").unwrap();
        assert_eq!(s.roi, RoiSpec::Centred);
        assert!(toml::from_str::<GeometrySettings>("table_z = 0.0\n").is_err());
        // The table plane is [cell] table_z_m, not a key of [geometry].
        assert!(toml::from_str::<GeometrySettings>("table_z_m = 0.0\n").is_err());
    }
}
