//! The simulated camera (a [`FrameSource`]) and the oracle perception.
//!
//! [`SimCamera`] renders the world as it is now: eye-to-hand from the fixed camera,
//! eye-in-hand from the arm's current tool pose (read from the fake arm), the same
//! [`Frame`] type as V4L2 with CLOCK_MONOTONIC timestamps. [`OracleModel`] is a
//! [`GraspModel`] that answers from the truth of the last rendered frame: the named
//! object's visible box and its first grasp rectangle, projected from the scene. It
//! separates the geometry and arm loop from perception.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use image::RgbImage;

use super::cell::CellViews;
use super::dataset::JAW_M;
use super::labels::{grasp_rect, working_boxes};
use super::render::View;
use super::scene::Scene;
use super::world::{GripperModel, World};
use crate::camera::{CameraError, Frame, FrameSource, FrameStats, StreamFormat};
use crate::geometry::frames::{rot_x, rot_z};
use crate::geometry::{Base, HandEyeSetup, Pose, Tool};
use crate::model::decode::crop_region;
use crate::model::{GraspModel, Head, ModelError, PixelBox, QueryOutput, QueryTimings};
use nalgebra::Vector3;

/// What the camera last drew: the truth the oracle and the annotated images use.
#[derive(Clone)]
pub struct Truth {
    pub view: View,
    pub scene: Scene,
    /// Per object: the visible box in working pixels.
    pub boxes: Vec<Option<[u32; 4]>>,
}

/// Reads the arm's tool pose now (the fake arm's measured pose).
pub type ToolProbe = Box<dyn Fn() -> Pose<Base, Tool> + Send>;

pub struct SimCamera {
    cell: Arc<CellViews>,
    world: Arc<Mutex<World>>,
    setup: HandEyeSetup,
    tool: ToolProbe,
    pub truth: Arc<Mutex<Option<Truth>>>,
    /// Draw the gripper and the wrist (eye-to-hand views only: a wrist camera sits on the
    /// arm above them, where the simple solids would enclose it).
    pub draw_gripper: bool,
    frame: Frame,
    stats: FrameStats,
}

impl SimCamera {
    pub fn new(cell: Arc<CellViews>, world: Arc<Mutex<World>>, setup: HandEyeSetup, tool: ToolProbe) -> SimCamera {
        SimCamera {
            cell,
            world,
            setup,
            tool,
            truth: Arc::new(Mutex::new(None)),
            draw_gripper: false,
            frame: Frame::empty(),
            stats: FrameStats::default(),
        }
    }
}

impl FrameSource for SimCamera {
    fn latest(&mut self, _timeout: Duration) -> Result<&Frame, CameraError> {
        let tool = (self.tool)();
        let view = match self.setup {
            HandEyeSetup::EyeInHand => self.cell.wrist_view(&tool),
            HandEyeSetup::EyeToHand => View { base_t_camera: self.cell.base_t_camera },
        };
        let (scene, gripper) = {
            let world = self.world.lock().unwrap_or_else(|p| p.into_inner());
            let draw = self.draw_gripper && self.setup == HandEyeSetup::EyeToHand;
            (world.scene_at(&tool), if draw { world.gripper.solids(&tool, world.gripper_position) } else { Vec::new() })
        };
        let out = self.cell.renderer.render_with(&scene, &gripper, &view, None);
        let boxes =
            working_boxes(&out, &self.cell.map, scene.objects.len()).into_iter().map(|b| b.map(|(b, _)| b)).collect();
        *self.truth.lock().unwrap_or_else(|p| p.into_inner()) = Some(Truth { view, scene, boxes });
        self.stats.captured += 1;
        self.stats.delivered += 1;
        self.frame = Frame::rendered(out.rgb, self.stats.captured as u32 - 1, self.stats.captured);
        Ok(&self.frame)
    }

    fn stats(&self) -> FrameStats {
        self.stats
    }

    fn format(&self) -> StreamFormat {
        StreamFormat::rgb(self.cell.renderer.width(), self.cell.renderer.height(), 0.0)
    }

    fn describe(&self) -> String {
        format!("simulated camera ({:?})", self.setup)
    }
}

/// Perception from the truth: the named object's visible box and its first grasp whose
/// fingers come down clear of the other objects (as a good grasp detector would pick).
pub struct OracleModel {
    pub cell: Arc<CellViews>,
    pub truth: Arc<Mutex<Option<Truth>>>,
    pub gripper: GripperModel,
    /// Fingertip height at the grasp, the pre-grasp clearance above it and the extra
    /// opening, metres (from the configuration).
    pub grasp_z_m: f64,
    pub approach_m: f64,
    pub margin_m: f64,
}

impl OracleModel {
    fn clear(&self, scene: &Scene, g: &super::scene::GraspSpec) -> bool {
        let w = World::new(scene.clone(), self.gripper);
        let yaw = g.yaw + self.gripper.finger_axis_rad;
        let at = |z: f64| {
            Pose::<Base, Tool>::from_parts(
                rot_z(yaw) * rot_x(std::f64::consts::PI),
                Vector3::new(g.x, g.y, z + self.gripper.tcp_offset_m),
            )
        };
        let opening = (g.width_m + self.margin_m).min(self.gripper.max_opening_m);
        w.check_move(&at(self.grasp_z_m + self.approach_m), &at(self.grasp_z_m), opening).is_none()
    }
}

impl GraspModel for OracleModel {
    fn working_size(&self) -> u32 {
        self.cell.map.working
    }

    fn head(&self) -> Head {
        Head::Mlp
    }

    fn query(&mut self, _working: &RgbImage, object: &str) -> Result<QueryOutput, ModelError> {
        let t = Instant::now();
        let truth = self
            .truth
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
            .ok_or_else(|| ModelError::BadOutput("the oracle has seen no frame".into()))?;
        let k = truth
            .scene
            .find(object)
            .ok_or_else(|| ModelError::BoxDecode(format!("no single \"{object}\" in the scene")))?;
        let b = truth.boxes[k].ok_or_else(|| ModelError::BoxDecode(format!("the {object} is not in view")))?;
        let specs = truth.scene.objects[k].grasps();
        let spec = *specs
            .iter()
            .find(|g| self.clear(&truth.scene, g))
            .or(specs.first())
            .ok_or_else(|| ModelError::BadOutput(format!("{object}: no grasp")))?;
        let g = grasp_rect(&self.cell.renderer, &truth.view, &self.cell.map, &spec, self.cell.grasp_plane_z_m, JAW_M)
            .ok_or_else(|| ModelError::BadOutput("grasp behind the camera".into()))?;
        let bbox = PixelBox { x1: b[0] as i64, y1: b[1] as i64, x2: b[2] as i64, y2: b[3] as i64 };
        let n = self.cell.map.working as i64;
        Ok(QueryOutput {
            object: object.to_string(),
            detect_ids: Vec::new(),
            bbox,
            crop: crop_region(bbox, n, n),
            actions: Vec::new(),
            grasp_ids: Vec::new(),
            grasp: g,
            timings: QueryTimings { grasp: t.elapsed(), ..Default::default() },
        })
    }
}
