//! Pixel grasp (x, y, w, h, θ) in camera pixels → a top-down grasp pose in the base frame
//! (undistort, back-project, meet the table plane; the image angle becomes a base yaw and the
//! pixel width metres at the grasp depth).
//!
//! Every point of interest (the centre, both ends of the opening, both ends of the jaw)
//! is undistorted, back-projected and intersected with the horizontal plane the camera
//! sees (table + object height), so yaw and width stay right under camera tilt and lens
//! distortion, where the "yaw = α − θ, width = w·Z/f" shortcuts do not.

use std::f64::consts::{FRAC_PI_2, PI};

use nalgebra::{Vector2, Vector3};
use serde::Serialize;

use super::extrinsics::Extrinsics;
use super::frames::{wrap_pi, Base, Camera, KortexPose, Point, Pose, Tool};
use super::intrinsics::{Intrinsics, UndistortCriteria};
use super::GeometryError;
use crate::grasp::GraspRect;

/// Tunables of the pixel → pose step (from [`super::GeometrySettings`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelToPoseOptions {
    /// Height of the table plane in the base frame, metres.
    pub table_z_m: f64,
    /// Assumed height of the object's top surface above the table (the plane the image
    /// rays are intersected with), metres. One RGB image cannot measure it.
    pub object_height_m: f64,
    /// How far below the top surface the fingertips close, metres.
    pub grasp_depth_m: f64,
    /// Distance from the commanded Kortex tool frame to the grasp point between the
    /// fingertips, along tool +z (0 when the arm's tool transform already ends there).
    pub tcp_offset_m: f64,
    /// Direction in which the fingers open, in the tool x–y plane (0: along tool x).
    pub finger_axis_rad: f64,
    /// Rays closer than this to the table plane are refused (grazing rays magnify every
    /// pixel error into a long slide along the table).
    pub min_ray_elevation_rad: f64,
    pub undistort: UndistortCriteria,
}

impl Default for PixelToPoseOptions {
    fn default() -> Self {
        PixelToPoseOptions {
            table_z_m: 0.0,
            object_height_m: 0.0,
            grasp_depth_m: 0.0,
            tcp_offset_m: 0.0,
            finger_axis_rad: 0.0,
            min_ray_elevation_rad: 10f64.to_radians(),
            undistort: UndistortCriteria::default(),
        }
    }
}

/// A top-down parallel-jaw grasp in the base frame.
#[derive(Debug, Clone, Copy)]
pub struct GraspPose {
    /// Grasp point (between the fingertips), base frame.
    pub position: Point<Base>,
    /// Where the centre ray met the top-surface plane.
    pub surface_point: Point<Base>,
    /// Yaw of the opening axis about base z, folded to (−90°, 90°].
    pub opening_yaw_rad: f64,
    /// Tool yaw (opening yaw + finger axis), the 180°-equivalent nearest the current
    /// tool yaw, then wrapped to (−180°, 180°].
    pub tool_yaw_rad: f64,
    /// Opening width between the two width end-points on the plane, metres.
    pub width_m: f64,
    /// Jaw size from h, metres.
    pub finger_m: f64,
    /// The commanded tool pose: Rz(tool yaw)·Rx(180°) at the grasp point + TCP offset.
    /// The daemon hands it to the arm as is (`arm::motion::GraspTarget`).
    pub tool_pose: Pose<Base, Tool>,
}

impl GraspPose {
    /// The tool pose in Kortex units.
    pub fn kortex(&self) -> KortexPose {
        KortexPose::from_pose(&self.tool_pose)
    }
}

/// Yaw of a tool pose's x axis about base z (for a top-down tool, its wrist angle).
pub fn tool_yaw(pose: &Pose<Base, Tool>) -> f64 {
    let r = pose.rotation().into_inner();
    r[(1, 0)].atan2(r[(0, 0)])
}

/// base_T_camera at exposure time: the calibration itself (eye-to-hand) or the measured
/// arm pose at capture times gripper_T_camera (eye-in-hand).
pub fn camera_pose(
    ext: &Extrinsics,
    arm_at_capture: Option<&Pose<Base, Tool>>,
) -> Result<Pose<Base, Camera>, GeometryError> {
    match ext {
        Extrinsics::EyeToHand { base_t_camera } => Ok(*base_t_camera),
        Extrinsics::EyeInHand { tool_t_camera } => match arm_at_capture {
            Some(b_t) => Ok(*b_t * *tool_t_camera),
            None => Err(GeometryError::MissingArmPose),
        },
    }
}

/// Intersects the viewing ray of a camera pixel with the plane z = `plane_z` (base).
pub fn pixel_ray_to_plane(
    intr: &Intrinsics,
    base_t_cam: &Pose<Base, Camera>,
    px: Vector2<f64>,
    plane_z: f64,
    opts: &PixelToPoseOptions,
) -> Result<Point<Base>, GeometryError> {
    let n = intr.undistort(px, &opts.undistort)?;
    let d = base_t_cam.transform_vector(&Vector3::new(n.x, n.y, 1.0));
    let o = base_t_cam.translation();
    let elevation = (d.z.abs() / d.norm()).asin();
    if elevation < opts.min_ray_elevation_rad {
        return Err(GeometryError::RayNearlyParallel {
            u: px.x,
            v: px.y,
            elevation_deg: elevation.to_degrees(),
            min_deg: opts.min_ray_elevation_rad.to_degrees(),
        });
    }
    let s = (plane_z - o.z) / d.z;
    if s <= 0.0 {
        return Err(GeometryError::PlaneBehindCamera { u: px.x, v: px.y, plane_z });
    }
    Ok(Point::new((o + d * s).into()))
}

/// The pixel → pose step: undistort the centre and the jaw ends, intersect their rays with the
/// grasp plane, and read yaw and opening from the jaw ends' base-frame points.
///
/// `grasp` is in camera pixels (map working-image grasps with
/// [`super::working::WorkingImageMap::grasp_to_camera`] first); `current_tool_yaw_rad`
/// decides which of the two equivalent parallel-gripper yaws is sent.
pub fn pixel_to_pose(
    intr: &Intrinsics,
    base_t_cam: &Pose<Base, Camera>,
    grasp: &GraspRect,
    opts: &PixelToPoseOptions,
    current_tool_yaw_rad: f64,
) -> Result<GraspPose, GeometryError> {
    let g = grasp;
    if ![g.x, g.y, g.w, g.h, g.theta_deg].iter().all(|v| v.is_finite()) || g.w <= 0.0 || g.h < 0.0 {
        return Err(GeometryError::BadArgument(format!(
            "grasp {g:?}: x, y, w, h, θ must be finite with w > 0 and h ≥ 0"
        )));
    }
    // Pixel centres are integers, so the image covers [−0.5, width − 0.5]. Outside it the
    // pose would come from extrapolating the lens model onto a table nobody has seen.
    let inside = |v: f64, n: u32| (-0.5..=f64::from(n) - 0.5).contains(&v);
    if !inside(g.x, intr.width) || !inside(g.y, intr.height) {
        return Err(GeometryError::GraspOutsideImage { x: g.x, y: g.y, width: intr.width, height: intr.height });
    }
    let surface_z = opts.table_z_m + opts.object_height_m;
    let grasp_z = surface_z - opts.grasp_depth_m;
    if grasp_z < opts.table_z_m - 1e-9 {
        return Err(GeometryError::GraspBelowTable {
            depth_m: opts.grasp_depth_m,
            object_height_m: opts.object_height_m,
        });
    }
    let th = g.theta_deg.to_radians();
    let c = Vector2::new(g.x, g.y);
    let along = Vector2::new(th.cos(), th.sin()); // w side, y-down image coordinates
    let across = Vector2::new(-th.sin(), th.cos()); // h side
    let hit = |px: Vector2<f64>| pixel_ray_to_plane(intr, base_t_cam, px, surface_z, opts);

    let centre = hit(c)?;
    let e_plus = hit(c + along * (g.w / 2.0))?;
    let e_minus = hit(c - along * (g.w / 2.0))?;
    let a = e_plus.p - e_minus.p;
    let width_m = a.norm();
    let finger_m =
        if g.h > 0.0 { (hit(c + across * (g.h / 2.0))?.p - hit(c - across * (g.h / 2.0))?.p).norm() } else { 0.0 };

    let opening_yaw_rad = fold_half_turn(a.y.atan2(a.x), 0.0);
    let tool_yaw_rad = wrap_pi(fold_half_turn(opening_yaw_rad + opts.finger_axis_rad, current_tool_yaw_rad));

    let position = Point::<Base>::xyz(centre.p.x, centre.p.y, grasp_z);
    // Tool z points down (−z base): the commanded frame sits tcp_offset above the grasp point.
    let tool_pose = Pose::<Base, Tool>::top_down(position.p.x, position.p.y, grasp_z + opts.tcp_offset_m, tool_yaw_rad);
    log::debug!(
        "pixel grasp {g:?} -> base ({:.4}, {:.4}, {:.4}) m, tool yaw {:.2}°, width {:.4} m",
        position.p.x,
        position.p.y,
        position.p.z,
        tool_yaw_rad.to_degrees(),
        width_m
    );
    Ok(GraspPose { position, surface_point: centre, opening_yaw_rad, tool_yaw_rad, width_m, finger_m, tool_pose })
}

/// Picks the angle ≡ `a` (mod π) nearest `reference`: in (reference − π/2, reference + π/2].
pub fn fold_half_turn(a: f64, reference: f64) -> f64 {
    let mut d = (a - reference).rem_euclid(PI); // [0, π)
    if d > FRAC_PI_2 {
        d -= PI;
    }
    reference + d
}

/// What `graspd pixel-to-pose` prints (exactly these keys).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PixelToPoseReport {
    pub position_base_m: [f64; 3],
    /// The tool yaw sent to the arm (= kortex_pose.theta_z), degrees.
    pub yaw_deg: f64,
    pub width_m: f64,
    pub kortex_pose: KortexPose,
}

impl PixelToPoseReport {
    pub fn from_grasp(g: &GraspPose) -> Self {
        PixelToPoseReport {
            position_base_m: [g.position.p.x, g.position.p.y, g.position.p.z],
            yaw_deg: g.tool_yaw_rad.to_degrees(),
            width_m: g.width_m,
            kortex_pose: g.kortex(),
        }
    }
}

/// `graspd pixel-to-pose --intrinsics F --extrinsics F --table-z Z [--arm-pose …] --grasp x,y,w,h,θ`.
///
/// The grasp is in camera pixels. For eye-in-hand `arm_pose` (the pose at capture) is
/// required; for eye-to-hand it is optional and only picks the nearer of the two
/// equivalent wrist yaws. Object height, grasp depth and TCP offset are 0 here (the
/// daemon takes them from `[geometry]`).
pub fn pixel_to_pose_cli(
    intrinsics_path: &std::path::Path,
    extrinsics_path: &std::path::Path,
    table_z: f64,
    arm_pose: Option<KortexPose>,
    grasp_px: (f64, f64, f64, f64, f64),
) -> Result<PixelToPoseReport, GeometryError> {
    let (intr, _) = Intrinsics::load(intrinsics_path)?;
    let ext = super::extrinsics::load_extrinsics(extrinsics_path)?;
    let arm = arm_pose.map(|k| k.to_pose()).transpose()?;
    if !table_z.is_finite() {
        return Err(GeometryError::BadArgument(format!("table z {table_z} is not finite")));
    }
    let base_t_cam = camera_pose(&ext, arm.as_ref())?;
    let opts = PixelToPoseOptions { table_z_m: table_z, ..Default::default() };
    let (x, y, w, h, theta_deg) = grasp_px;
    let cur = arm.as_ref().map(tool_yaw).unwrap_or(0.0);
    let g = pixel_to_pose(&intr, &base_t_cam, &GraspRect { x, y, w, h, theta_deg }, &opts, cur)?;
    Ok(PixelToPoseReport::from_grasp(&g))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::frames::{rot_x, rot_z};
    use crate::geometry::intrinsics::Distortion;

    fn cam() -> Intrinsics {
        Intrinsics {
            width: 640,
            height: 480,
            fx: 600.0,
            fy: 600.0,
            cx: 320.0,
            cy: 240.0,
            skew: 0.0,
            dist: Distortion::none(),
        }
    }

    /// Camera 1 m above the origin looking straight down, image x along base x.
    fn straight_down() -> Pose<Base, Camera> {
        Pose::from_parts(rot_x(PI), Vector3::new(0.0, 0.0, 1.0))
    }

    /// Issue 15 item 12: a grasp centre outside the image is refused, not extrapolated.
    #[test]
    fn grasp_outside_the_image_is_refused() {
        for (x, y) in [(-100.0, 240.0), (640.0, 240.0), (320.0, -0.6), (320.0, 1e9)] {
            let g = GraspRect { x, y, w: 60.0, h: 30.0, theta_deg: 0.0 };
            let e = pixel_to_pose(&cam(), &straight_down(), &g, &PixelToPoseOptions::default(), 0.0).unwrap_err();
            assert!(matches!(e, GeometryError::GraspOutsideImage { width: 640, height: 480, .. }), "{e}");
            assert!(e.to_string().contains("outside the 640×480 camera image"), "{e}");
        }
        // The corners' pixel centres are inside.
        for (x, y) in [(0.0, 0.0), (639.0, 479.0), (-0.5, 479.5)] {
            let g = GraspRect { x, y, w: 6.0, h: 3.0, theta_deg: 0.0 };
            pixel_to_pose(&cam(), &straight_down(), &g, &PixelToPoseOptions::default(), 0.0).unwrap();
        }
    }

    #[test]
    fn hand_computed_straight_down() {
        // Camera x = base x, camera y = −base y. Pixel (380, 240) is 60 px right → 0.1 m at 1 m.
        let g = GraspRect { x: 380.0, y: 240.0, w: 60.0, h: 30.0, theta_deg: 0.0 };
        let r = pixel_to_pose(&cam(), &straight_down(), &g, &PixelToPoseOptions::default(), 0.0).unwrap();
        assert!((r.position.p - nalgebra::Point3::new(0.1, 0.0, 0.0)).norm() < 1e-12);
        assert!((r.width_m - 0.1).abs() < 1e-12 && (r.finger_m - 0.05).abs() < 1e-12);
        assert!(r.tool_yaw_rad.abs() < 1e-12);
        // θ = 30° clockwise on screen: image y down = base −y, so yaw = −30° (α − θ with α = 0).
        let g = GraspRect { theta_deg: 30.0, ..g };
        let r = pixel_to_pose(&cam(), &straight_down(), &g, &PixelToPoseOptions::default(), 0.0).unwrap();
        assert!((r.opening_yaw_rad.to_degrees() + 30.0).abs() < 1e-9, "{}", r.opening_yaw_rad.to_degrees());
    }

    #[test]
    fn half_turn_folding_prefers_the_smaller_wrist_turn() {
        assert!((fold_half_turn(100f64.to_radians(), 0.0).to_degrees() + 80.0).abs() < 1e-9);
        assert!((fold_half_turn(100f64.to_radians(), 150f64.to_radians()).to_degrees() - 100.0).abs() < 1e-9);
        assert!((fold_half_turn(-10f64.to_radians(), 170f64.to_radians()).to_degrees() - 170.0).abs() < 1e-9);
        let g = GraspRect { x: 320.0, y: 240.0, w: 60.0, h: 0.0, theta_deg: 80.0 };
        // Opening yaw −80°; wrist currently at +90° → send +100°, not −80°.
        let r = pixel_to_pose(&cam(), &straight_down(), &g, &PixelToPoseOptions::default(), FRAC_PI_2).unwrap();
        assert!((r.tool_yaw_rad.to_degrees() - 100.0).abs() < 1e-9, "{}", r.tool_yaw_rad.to_degrees());
        assert!((r.kortex().theta_z - 100.0).abs() < 1e-9 && (r.kortex().theta_x - 180.0).abs() < 1e-9);
    }

    #[test]
    fn depth_tcp_and_finger_axis() {
        let opts = PixelToPoseOptions {
            table_z_m: -0.1,
            object_height_m: 0.05,
            grasp_depth_m: 0.02,
            tcp_offset_m: 0.15,
            finger_axis_rad: FRAC_PI_2,
            ..Default::default()
        };
        let g = GraspRect { x: 320.0, y: 240.0, w: 60.0, h: 10.0, theta_deg: 0.0 };
        let r = pixel_to_pose(&cam(), &straight_down(), &g, &opts, 0.0).unwrap();
        assert!((r.surface_point.p.z + 0.05).abs() < 1e-12);
        assert!((r.position.p.z + 0.07).abs() < 1e-12);
        assert!((r.tool_pose.translation().z - 0.08).abs() < 1e-12);
        assert!((r.tool_yaw_rad - FRAC_PI_2).abs() < 1e-12);
        // Plane at z = −0.05, camera at 1: depth 1.05, so 60 px → 0.105 m.
        assert!((r.width_m - 0.105).abs() < 1e-12);
        let bad = PixelToPoseOptions { grasp_depth_m: 0.06, ..opts };
        assert!(matches!(
            pixel_to_pose(&cam(), &straight_down(), &g, &bad, 0.0),
            Err(GeometryError::GraspBelowTable { .. })
        ));
    }

    #[test]
    fn degenerate_rays_are_refused() {
        // Camera looking horizontally along base x: the principal ray never meets the table.
        let horizontal =
            Pose::<Base, Camera>::from_parts(rot_z(-FRAC_PI_2) * rot_x(-FRAC_PI_2), Vector3::new(0.0, 0.0, 0.5));
        let g = GraspRect { x: 320.0, y: 240.0, w: 20.0, h: 0.0, theta_deg: 0.0 };
        let e = pixel_to_pose(&cam(), &horizontal, &g, &PixelToPoseOptions::default(), 0.0).unwrap_err();
        assert!(matches!(e, GeometryError::RayNearlyParallel { .. }), "{e}");
        // Camera below the table looking down: the plane is behind it.
        let under = Pose::<Base, Camera>::from_parts(rot_x(PI), Vector3::new(0.0, 0.0, -0.5));
        let e = pixel_to_pose(&cam(), &under, &g, &PixelToPoseOptions::default(), 0.0).unwrap_err();
        assert!(matches!(e, GeometryError::PlaneBehindCamera { .. }), "{e}");
        let e =
            pixel_to_pose(&cam(), &straight_down(), &GraspRect { w: 0.0, ..g }, &PixelToPoseOptions::default(), 0.0)
                .unwrap_err();
        assert!(matches!(e, GeometryError::BadArgument(_)));
    }

    #[test]
    fn eye_in_hand_needs_the_arm_pose() {
        let ext = Extrinsics::EyeInHand { tool_t_camera: Pose::identity() };
        assert!(matches!(camera_pose(&ext, None), Err(GeometryError::MissingArmPose)));
    }

    #[test]
    fn report_serialises_to_the_documented_keys() {
        let g = GraspRect { x: 380.0, y: 240.0, w: 60.0, h: 30.0, theta_deg: 0.0 };
        let r = pixel_to_pose(&cam(), &straight_down(), &g, &PixelToPoseOptions::default(), 0.0).unwrap();
        let v: serde_json::Value = serde_json::to_value(PixelToPoseReport::from_grasp(&r)).unwrap();
        let keys: Vec<&String> = v.as_object().unwrap().keys().collect();
        assert_eq!(keys, ["kortex_pose", "position_base_m", "width_m", "yaw_deg"]);
        let k: Vec<&String> = v["kortex_pose"].as_object().unwrap().keys().collect();
        assert_eq!(k, ["theta_x", "theta_y", "theta_z", "x", "y", "z"]);
        assert_eq!(v["position_base_m"].as_array().unwrap().len(), 3);
    }
}
