//! The configured cell as the simulator sees it: the camera, both viewpoints, the
//! working-image map, the workspace and where objects may stand.

use std::path::Path;

use nalgebra::{Rotation3, Unit, Vector2, Vector3};

use super::render::{Renderer, View};
use super::scene::{CellStyle, Placement, SceneObject};
use super::{Rng, SimError};
use crate::arm::settings::WorkspaceBox as Workspace;
use crate::config::Config;
use crate::geometry::{
    camera_pose, load_extrinsics, Base, Camera, Extrinsics, HandEyeSetup, Intrinsics, KortexPose, Pose, Tool,
    WorkingImageMap,
};

/// The observe pose when `[dry_run] capture_pose` is not set: top-down, 22 cm above the table.
pub const DEFAULT_OBSERVE: KortexPose =
    KortexPose { x: 0.45, y: 0.0, z: 0.22, theta_x: 180.0, theta_y: 0.0, theta_z: 90.0 };

/// Where the arm waits in an eye-to-hand cell (its Home): high and back towards the base, out
/// of the fixed camera's view, so that the frame a command perceives shows the table and not
/// the arm. The observe pose above the scene would hide objects behind the gripper.
pub const EYE_TO_HAND_PARK: KortexPose =
    KortexPose { x: 0.15, y: 0.0, z: 0.45, theta_x: 180.0, theta_y: 0.0, theta_z: 90.0 };

/// The two ways a cell's camera can be mounted, with their nominal poses.
pub struct CellViews {
    pub renderer: Renderer,
    pub map: WorkingImageMap,
    /// The wrist camera in the tool frame (the configured one when mode is eye-in-hand,
    /// else a nominal 6 cm / 3 cm mount).
    pub tool_t_camera: Pose<Tool, Camera>,
    /// The tool pose the wrist camera looks from.
    pub observe: Pose<Base, Tool>,
    /// The fixed camera (the configured one when mode is eye-to-hand, else a nominal
    /// camera looking at the observe view's centre: 50 cm above the table, 22° from vertical,
    /// in graspd's style; 62 cm up, from behind and to the side, in the workshop style).
    pub base_t_camera: Pose<Base, Camera>,
    /// How the simulator draws the cell (`[sim] style`).
    pub style: CellStyle,
    pub configured: HandEyeSetup,
    pub workspace: Workspace,
    pub table_z_m: f64,
    /// The plane pixel → pose intersects rays with (table + assumed object height).
    pub grasp_plane_z_m: f64,
}

/// A camera pose of one scene.
#[derive(Debug, Clone, Copy)]
pub struct SampledView {
    pub setup: HandEyeSetup,
    pub view: View,
    /// The tool pose (eye-in-hand).
    pub tool: Option<Pose<Base, Tool>>,
}

fn small_rotation(rng: &mut Rng, max_deg: f64) -> Rotation3<f64> {
    let axis = Vector3::new(rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), rng.range(-1.0, 1.0));
    if axis.norm() < 1e-6 {
        return Rotation3::identity();
    }
    Rotation3::from_axis_angle(&Unit::new_normalize(axis), rng.range(-max_deg, max_deg).to_radians())
}

impl CellViews {
    /// From a loaded configuration (paths already resolved against its folder).
    pub fn from_config(cfg: &Config) -> Result<CellViews, SimError> {
        let (intr, _) = Intrinsics::load(&cfg.geometry.intrinsics_path)?;
        let ext = load_extrinsics(&cfg.geometry.extrinsics_path)?;
        Self::new(intr, &ext, cfg, &cfg.geometry.extrinsics_path)
    }

    fn new(intr: Intrinsics, ext: &Extrinsics, cfg: &Config, _ext_path: &Path) -> Result<CellViews, SimError> {
        let g = &cfg.geometry;
        let map = WorkingImageMap::new(g.roi, intr.width, intr.height, g.working_size)?;
        let crit = g.options().undistort;
        let renderer = Renderer::new(&intr, &crit);
        let observe = cfg.dry_run.capture_pose.unwrap_or(DEFAULT_OBSERVE).to_pose()?;
        let tool_t_camera = match ext {
            Extrinsics::EyeInHand { tool_t_camera } => *tool_t_camera,
            Extrinsics::EyeToHand { .. } => Pose::from_parts(Rotation3::identity(), Vector3::new(0.0, 0.06, -0.03)),
        };
        // The cell's one table plane ([cell] table_z_m), the one geometry and the arm read.
        let table_z_m = cfg.cell.table_z_m;
        let grasp_plane_z_m = table_z_m + g.object_height_m;
        let base_t_camera = match ext {
            Extrinsics::EyeToHand { base_t_camera } => *base_t_camera,
            Extrinsics::EyeInHand { .. } => {
                // Aim the ROI's centre pixel at the table point the wrist camera's ROI centre sees.
                let wrist = View { base_t_camera: observe * tool_t_camera };
                let (cu, cv) =
                    map.working_to_camera((map.working as f64 - 1.0) / 2.0, (map.working as f64 - 1.0) / 2.0);
                let n = intr.undistort(Vector2::new(cu, cv), &crit)?;
                let ray_cam = Vector3::new(n.x, n.y, 1.0).normalize();
                let d = wrist.base_t_camera.rotation() * ray_cam;
                let o = wrist.base_t_camera.translation();
                let target = o + d * ((table_z_m - o.z) / d.z);
                let eye = target
                    + match cfg.sim.style {
                        CellStyle::Graspd => Vector3::new(0.20, 0.0, 0.50),
                        CellStyle::Workshop => Vector3::new(0.24, 0.12, 0.62),
                    };
                let z = (target - eye).normalize();
                // Image x along base −y, so the picture is upright for someone at the arm's base.
                let x = (Vector3::new(0.0, -1.0, 0.0) - z * -z.y).normalize();
                let y = z.cross(&x);
                let r0 = Rotation3::from_basis_unchecked(&[x, y, z]);
                let align = Rotation3::rotation_between(&ray_cam, &Vector3::z()).unwrap_or_else(Rotation3::identity);
                Pose::from_parts(r0 * align, eye)
            }
        };
        Ok(CellViews {
            renderer,
            map,
            tool_t_camera,
            observe,
            base_t_camera,
            style: cfg.sim.style,
            configured: ext.setup(),
            workspace: cfg.arm.workspace,
            table_z_m,
            grasp_plane_z_m,
        })
    }

    /// The wrist camera's view from a tool pose.
    pub fn wrist_view(&self, tool: &Pose<Base, Tool>) -> View {
        let ext = Extrinsics::EyeInHand { tool_t_camera: self.tool_t_camera };
        View { base_t_camera: camera_pose(&ext, Some(tool)).expect("eye-in-hand with a pose") }
    }

    /// One of the two nominal viewpoints, exactly.
    pub fn nominal_view(&self, setup: HandEyeSetup) -> SampledView {
        match setup {
            HandEyeSetup::EyeInHand => {
                SampledView { setup, view: self.wrist_view(&self.observe), tool: Some(self.observe) }
            }
            HandEyeSetup::EyeToHand => {
                SampledView { setup, view: View { base_t_camera: self.base_t_camera }, tool: None }
            }
        }
    }

    /// A camera pose near one of the two nominal viewpoints (small random variation, so
    /// that a model trained on them works from either).
    pub fn sample_view(&self, rng: &mut Rng, setup: HandEyeSetup) -> SampledView {
        match setup {
            HandEyeSetup::EyeInHand => {
                let k = KortexPose::from_pose(&self.observe);
                let jittered = KortexPose {
                    x: k.x + rng.range(-0.02, 0.02),
                    y: k.y + rng.range(-0.02, 0.02),
                    z: k.z + rng.range(-0.02, 0.03),
                    theta_x: k.theta_x + rng.range(-3.0, 3.0),
                    theta_y: k.theta_y + rng.range(-3.0, 3.0),
                    theta_z: k.theta_z + rng.range(-8.0, 8.0),
                };
                let tool = jittered.to_pose().expect("finite pose");
                SampledView { setup, view: self.wrist_view(&tool), tool: Some(tool) }
            }
            HandEyeSetup::EyeToHand => {
                let t = self.base_t_camera.translation()
                    + Vector3::new(rng.range(-0.015, 0.015), rng.range(-0.015, 0.015), rng.range(-0.015, 0.015));
                let r = small_rotation(rng, 1.5) * self.base_t_camera.rotation();
                SampledView { setup, view: View { base_t_camera: Pose::from_parts(r, t) }, tool: None }
            }
        }
    }

    /// The base-frame rectangle of table the working image can see (inset), cut to the workspace.
    pub fn table_region(&self, view: &View) -> ((f64, f64), (f64, f64)) {
        let m = &self.map;
        let crit = Default::default();
        let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
        let o = view.base_t_camera.translation();
        for (i, j) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)] {
            let (u, v) = m.working_to_camera(i * (m.working as f64 - 1.0), j * (m.working as f64 - 1.0));
            let Ok(n) = self.renderer.intrinsics.undistort(Vector2::new(u, v), &crit) else { continue };
            let d = view.base_t_camera.rotation() * Vector3::new(n.x, n.y, 1.0);
            if d.z >= -1e-6 {
                continue;
            }
            let p = o + d * ((self.table_z_m - o.z) / d.z);
            (x0, x1, y0, y1) = (x0.min(p.x), x1.max(p.x), y0.min(p.y), y1.max(p.y));
        }
        let w = &self.workspace;
        ((x0.max(w.x_min), x1.min(w.x_max)), (y0.max(w.y_min), y1.min(w.y_max)))
    }

    /// The object stands inside the workspace and (wholly, for a graspable object; its
    /// centre, for a distractor) inside the working image, with a small margin.
    pub fn fits(&self, view: &View, o: &SceneObject) -> bool {
        let (hx, hy) = o.footprint_half();
        let (s, c) = o.yaw().sin_cos();
        let w = &self.workspace;
        let m = &self.map;
        let (lo, hi) = (m.x0 as f64 + 3.0, m.x0 as f64 + m.side as f64 - 4.0);
        let (vlo, vhi) = (m.y0 as f64 + 3.0, m.y0 as f64 + m.side as f64 - 4.0);
        let inside = |p: Vector3<f64>| match self.renderer.project(view, &p) {
            Some(px) => px.x >= lo && px.x <= hi && px.y >= vlo && px.y <= vhi,
            None => false,
        };
        let z0 = self.table_z_m;
        for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
            let (x, y) = (o.x + c * sx * hx - s * sy * hy, o.y + s * sx * hx + c * sy * hy);
            if x < w.x_min || x > w.x_max || y < w.y_min || y > w.y_max {
                return false;
            }
            if o.kind.is_target() && !(inside(Vector3::new(x, y, z0)) && inside(Vector3::new(x, y, z0 + o.height()))) {
                return false;
            }
        }
        inside(Vector3::new(o.x, o.y, z0 + o.height() / 2.0))
    }

    /// A placement for the generator in this view.
    pub fn placement<'a>(&self, view: &View, fits: &'a dyn Fn(&SceneObject) -> bool) -> Placement<'a> {
        let (x, y) = self.table_region(view);
        Placement { x, y, fits }
    }
}
