//! The cell's physical state for the fake arm: the scene on the table, what the gripper
//! holds, and the collisions worth a fault.
//!
//! The gripper is a Robotiq 2F-85: position 0 = open (85 mm) … 1 = closed, both fingers
//! closing together. Closing on an object the fingers stop at the object's extent
//! across the jaw (the widest cross-section between the pads), the object centres itself
//! between them and then moves with the tool until the gripper opens. Finger pads: 22 mm
//! wide, from the fingertip up 30 mm; the palm is not modelled.

use nalgebra::Vector3;

use super::scene::Scene;
use super::solids::Solid;
use crate::geometry::{grasp::tool_yaw, Base, Point, Pose, Tool};

type V3 = Vector3<f64>;

/// A 2F-85's geometry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripperModel {
    pub max_opening_m: f64,
    pub pad_width_m: f64,
    pub pad_height_m: f64,
    pub finger_thickness_m: f64,
    /// Opening direction in the tool x–y plane (`geometry.finger_axis_deg`), radians.
    pub finger_axis_rad: f64,
    /// Tool frame → fingertip centre along tool z (`geometry.tcp_offset_m`).
    pub tcp_offset_m: f64,
}

impl Default for GripperModel {
    fn default() -> Self {
        GripperModel {
            max_opening_m: 0.085,
            pad_width_m: 0.022,
            pad_height_m: 0.03,
            finger_thickness_m: 0.01,
            finger_axis_rad: 0.0,
            tcp_offset_m: 0.0,
        }
    }
}

impl GripperModel {
    pub fn opening_at(&self, position: f64) -> f64 {
        self.max_opening_m * (1.0 - position.clamp(0.0, 1.0))
    }

    pub fn position_for(&self, opening_m: f64) -> f64 {
        (1.0 - opening_m / self.max_opening_m).clamp(0.0, 1.0)
    }

    /// The gripper and the wrist above it as a camera sees them, at `position`: two fingers,
    /// the 2F-85's body and the Gen3's last link, for a tool pointing down (graspd's grasps
    /// are top-down; the solids turn about base z only). Sizes are the parts' outer ones,
    /// rounded: fingers 65 mm from tip to body, a 150 × 70 × 90 mm body, a 45 mm-radius
    /// link 200 mm up. Drawn by the simulated camera, never collided with (the envelope
    /// check keeps the tool above the table, and the fingers' own contacts are modelled).
    pub fn solids(&self, tool: &Pose<Base, Tool>, position: f64) -> Vec<Solid> {
        use crate::geometry::{
            GRIPPER_BODY_M, GRIPPER_FINGER_M as FINGER_M, GRIPPER_HALF_WIDTH_M, WRIST_LINK_M as LINK_M,
        };
        const BODY_HALF: [f64; 3] = [GRIPPER_HALF_WIDTH_M, 0.035, GRIPPER_BODY_M / 2.0];
        const LINK_R_M: f64 = 0.045;
        let (c, u, _, down) = self.frame(tool);
        let up = -down;
        let yaw = u.y.atan2(u.x);
        let half_t = self.finger_thickness_m / 2.0;
        let opening = self.opening_at(position);
        let mut solids: Vec<Solid> = [-1.0, 1.0]
            .into_iter()
            .map(|side| Solid::Cuboid {
                c: c + u * side * (opening / 2.0 + half_t) + up * (FINGER_M / 2.0),
                half: V3::new(half_t, self.pad_width_m / 2.0, FINGER_M / 2.0),
                yaw,
            })
            .collect();
        let body = c + up * (FINGER_M + BODY_HALF[2]);
        solids.push(Solid::Cuboid { c: body, half: V3::from(BODY_HALF), yaw });
        let top = body + up * BODY_HALF[2];
        let (z0, z1) = (top.z.min(top.z + up.z * LINK_M), top.z.max(top.z + up.z * LINK_M));
        solids.push(Solid::Cylinder { x: top.x, y: top.y, r: LINK_R_M, z0, z1, inner: 0.0, floor: 0.0 });
        solids
    }

    /// Fingertip centre, opening axis and jaw axis (unit, base frame) of a tool pose.
    fn frame(&self, tool: &Pose<Base, Tool>) -> (V3, V3, V3, V3) {
        let r = tool.rotation();
        let (s, c) = self.finger_axis_rad.sin_cos();
        let z = r * V3::z();
        (tool.translation() + z * self.tcp_offset_m, r * V3::new(c, s, 0.0), r * V3::new(-s, c, 0.0), -z)
    }
}

/// An object carried by the gripper: its pose relative to the tool.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Held {
    pub index: usize,
    /// The object's base point (bottom centre) in tool coordinates.
    pub in_tool: Point<Tool>,
    /// Object yaw minus tool yaw, radians.
    pub yaw_rel: f64,
    /// The fingers' opening when they stopped, metres.
    pub width_m: f64,
}

/// What happened, for the trial log and tests.
#[derive(Debug, Clone, PartialEq)]
pub enum WorldEvent {
    Grasped { index: usize, width_m: f64 },
    ClosedOnNothing,
    Released { index: usize },
    Collision { what: String },
}

#[derive(Debug, Clone)]
pub struct World {
    pub scene: Scene,
    pub gripper: GripperModel,
    pub held: Option<Held>,
    pub events: Vec<WorldEvent>,
    /// Where the fingers are now (0 open … 1 closed), for drawing them.
    pub gripper_position: f64,
}

impl World {
    pub fn new(scene: Scene, gripper: GripperModel) -> World {
        World { scene, gripper, held: None, events: Vec::new(), gripper_position: 0.0 }
    }

    /// The scene as it is with the tool at `tool`: a held object is where the gripper carries it.
    pub fn scene_at(&self, tool: &Pose<Base, Tool>) -> Scene {
        let mut s = self.scene.clone();
        if let Some(h) = &self.held {
            let p = tool.transform_point(&h.in_tool).p;
            let o = &mut s.objects[h.index];
            o.x = p.x;
            o.y = p.y;
            o.lift_m = (p.z - s.table_z_m).max(0.0);
            o.yaw_deg = (tool_yaw(tool) + h.yaw_rel).to_degrees();
        }
        s
    }

    fn inside_any(&self, scene: &Scene, p: &V3) -> Option<usize> {
        scene.objects.iter().enumerate().find_map(|(k, o)| {
            if self.held.is_some_and(|h| h.index == k) {
                return None;
            }
            o.solids(scene.table_z_m).iter().any(|(s, _)| s.contains(p)).then_some(k)
        })
    }

    /// Checks a straight tool move with the gripper at `opening_m`: the fraction of the
    /// path at which a finger first touches an object or the table, and what it touched.
    pub fn check_move(&self, from: &Pose<Base, Tool>, to: &Pose<Base, Tool>, opening_m: f64) -> Option<(f64, String)> {
        let scene = &self.scene;
        let g = &self.gripper;
        let (c0, ..) = g.frame(from);
        let (c1, u, a, _) = g.frame(to);
        let steps = (((c1 - c0).norm() / 0.002).ceil() as usize).max(1);
        let half = opening_m / 2.0;
        for i in 0..=steps {
            let f = i as f64 / steps as f64;
            let c = c0 + (c1 - c0) * f;
            if c.z < scene.table_z_m - 1e-6 {
                return Some((f, "the table".into()));
            }
            // Only the moving fingers' volume: inner and outer faces, across the pad, up the pad.
            for side in [-1.0, 1.0] {
                for off in [half + 0.001, half + g.finger_thickness_m] {
                    for s in [-g.pad_width_m / 2.0, 0.0, g.pad_width_m / 2.0] {
                        for hz in [0.001, g.pad_height_m / 2.0, g.pad_height_m] {
                            let p = c + u * (side * off) + a * s + V3::z() * hz;
                            if let Some(k) = self.inside_any(scene, &p) {
                                return Some((f, format!("the {}", scene.objects[k].full_name())));
                            }
                        }
                    }
                }
            }
        }
        None
    }

    /// A move is about to start: the fault it runs into, if any (the move is cut there).
    pub fn on_move(&mut self, from: &Pose<Base, Tool>, to: &Pose<Base, Tool>, opening_m: f64) -> Option<(f64, String)> {
        let hit = self.check_move(from, to, opening_m);
        if let Some((_, what)) = &hit {
            self.events.push(WorldEvent::Collision { what: what.clone() });
        }
        hit
    }

    /// The gripper is commanded from `from` to `to` (0 open … 1 closed) with the tool at
    /// `tool`: the position where the fingers stop.
    pub fn on_gripper(&mut self, tool: &Pose<Base, Tool>, from: f64, to: f64) -> f64 {
        self.gripper_position = self.move_fingers(tool, from, to);
        self.gripper_position
    }

    fn move_fingers(&mut self, tool: &Pose<Base, Tool>, from: f64, to: f64) -> f64 {
        if to < from {
            // Opening: whatever was held is set down on the table where it is.
            if let Some(h) = self.held.take() {
                let s = self.scene_at_with(tool, &h);
                self.scene.objects[h.index] = s;
                self.scene.objects[h.index].lift_m = 0.0;
                self.events.push(WorldEvent::Released { index: h.index });
            }
            return to;
        }
        if let Some(h) = self.held {
            // Already holding: the fingers stay on it.
            return to.min(self.gripper.position_for(h.width_m));
        }
        if to == from {
            return to;
        }
        let g = self.gripper;
        let opening = g.opening_at(from);
        let (c, u, a, _) = g.frame(tool);
        // Horizontal rays from each finger's inner face towards the other, at three
        // points across the pad and three heights: the nearest surface each finger meets.
        let mut best: Option<(usize, f64, f64)> = None; // object, extent, centre offset along u
        for s in [-g.pad_width_m / 2.0, 0.0, g.pad_width_m / 2.0] {
            for hz in [0.002, g.pad_height_m / 2.0, g.pad_height_m - 0.002] {
                let base = c + a * s + V3::z() * hz;
                let plus = self.first_hit(&(base + u * (opening / 2.0)), &-u, opening);
                let minus = self.first_hit(&(base - u * (opening / 2.0)), &u, opening);
                if let (Some((kp, tp)), Some((km, tm))) = (plus, minus) {
                    if kp == km {
                        let extent = opening - tp - tm;
                        if best.is_none_or(|b| extent > b.1) {
                            best = Some((kp, extent, (tm - tp) / 2.0));
                        }
                    }
                }
            }
        }
        let Some((k, width, mid)) = best else {
            self.events.push(WorldEvent::ClosedOnNothing);
            return to;
        };
        let stop = g.position_for(width);
        if stop > to {
            // Commanded to stop before touching it.
            return to;
        }
        // The closing fingers push the object to the centre of the jaw.
        let o = &mut self.scene.objects[k];
        o.x -= u.x * mid;
        o.y -= u.y * mid;
        let bottom = Point::<Base>::xyz(o.x, o.y, self.scene.table_z_m + o.lift_m);
        let held = Held {
            index: k,
            in_tool: tool.inverse().transform_point(&bottom),
            yaw_rel: o.yaw() - tool_yaw(tool),
            width_m: width,
        };
        self.held = Some(held);
        self.events.push(WorldEvent::Grasped { index: k, width_m: width });
        stop
    }

    fn scene_at_with(&self, tool: &Pose<Base, Tool>, h: &Held) -> super::SceneObject {
        let p = tool.transform_point(&h.in_tool).p;
        let mut o = self.scene.objects[h.index].clone();
        o.x = p.x;
        o.y = p.y;
        o.yaw_deg = (tool_yaw(tool) + h.yaw_rel).to_degrees();
        o
    }

    /// Nearest object surface along the ray within `max` metres: (object, distance).
    fn first_hit(&self, o: &V3, d: &V3, max: f64) -> Option<(usize, f64)> {
        let mut best: Option<(usize, f64)> = None;
        for (k, obj) in self.scene.objects.iter().enumerate() {
            for (s, _) in obj.solids(self.scene.table_z_m) {
                if let Some(h) = s.hit(o, d, max) {
                    if best.is_none_or(|b| h.t < b.1) {
                        best = Some((k, h.t));
                    }
                }
            }
        }
        best
    }

    /// Index of the held object.
    pub fn held_index(&self) -> Option<usize> {
        self.held.map(|h| h.index)
    }
}

/// The fake arm's view of the cell: it asks the world where fingers stop and what a move hits.
impl crate::arm::kortex::fake::FakeWorld for World {
    fn opening_at(&self, position: f64) -> f64 {
        self.gripper.opening_at(position)
    }
    fn on_move(&mut self, from: &Pose<Base, Tool>, to: &Pose<Base, Tool>, opening_m: f64) -> Option<(f64, String)> {
        World::on_move(self, from, to, opening_m)
    }
    fn on_gripper(&mut self, tool: &Pose<Base, Tool>, from: f64, to: f64) -> f64 {
        World::on_gripper(self, tool, from, to)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::frames::{rot_x, rot_z};
    use crate::sim::scene::{Kind, SceneObject};

    fn world(objects: Vec<SceneObject>) -> World {
        World::new(Scene { objects, ..Scene::empty(0.0) }, GripperModel::default())
    }

    fn obj(kind: Kind, x: f64, y: f64, yaw_deg: f64, size_m: [f64; 3]) -> SceneObject {
        SceneObject { kind, colour: "red".into(), rgb: None, x, y, yaw_deg, size_m, lift_m: 0.0 }
    }

    /// Top-down tool at (x, y, z) with its x (opening) axis at `yaw`.
    fn tool(x: f64, y: f64, z: f64, yaw: f64) -> Pose<Base, Tool> {
        Pose::from_parts(rot_z(yaw) * rot_x(std::f64::consts::PI), Vector3::new(x, y, z))
    }

    #[test]
    fn closing_across_a_box_stops_at_its_width_and_carries_it() {
        let mut w = world(vec![obj(Kind::Box, 0.5, 0.0, 0.0, [0.1, 0.05, 0.05])]);
        // Opening across the box's width (base y), 3 mm off centre.
        let t = tool(0.5, 0.003, 0.02, std::f64::consts::FRAC_PI_2);
        let open = w.gripper.position_for(0.06);
        let stop = w.on_gripper(&t, open, 1.0);
        assert!((w.gripper.opening_at(stop) - 0.05).abs() < 1e-6, "{}", w.gripper.opening_at(stop));
        assert_eq!(w.held_index(), Some(0));
        // Centred between the fingers, then lifted with the tool.
        let lifted = tool(0.5, 0.003, 0.17, std::f64::consts::FRAC_PI_2);
        let s = w.scene_at(&lifted);
        assert!(
            (s.objects[0].y - 0.003).abs() < 1e-9 && (s.objects[0].lift_m - 0.15).abs() < 1e-9,
            "{:?}",
            s.objects[0]
        );
        // Opening sets it down where it is.
        w.on_gripper(&lifted, 1.0, open);
        assert_eq!(w.held_index(), None);
        assert_eq!(w.scene.objects[0].lift_m, 0.0);
    }

    #[test]
    fn along_the_long_side_or_beside_the_object_the_fingers_close_fully() {
        let mut w = world(vec![obj(Kind::Box, 0.5, 0.0, 0.0, [0.1, 0.05, 0.05])]);
        // 8 cm off to the side: nothing between the fingers.
        let stop = w.on_gripper(&tool(0.5, 0.08, 0.02, std::f64::consts::FRAC_PI_2), 0.2, 1.0);
        assert_eq!((stop, w.held_index()), (1.0, None));
        assert_eq!(w.events.last(), Some(&WorldEvent::ClosedOnNothing));
        // A ball stops the fingers at its diameter at the pad height.
        let mut w = world(vec![obj(Kind::Ball, 0.5, 0.0, 0.0, [0.06, 0.06, 0.06])]);
        let stop = w.on_gripper(&tool(0.5, 0.0, 0.02, 0.3), 0.0, 1.0);
        let width = w.gripper.opening_at(stop);
        assert!(width > 0.055 && width <= 0.06 + 1e-9, "{width}");
    }

    #[test]
    fn descending_onto_an_object_or_below_the_table_is_a_collision() {
        let w = world(vec![
            obj(Kind::Box, 0.5, 0.0, 0.0, [0.1, 0.05, 0.05]),
            obj(Kind::Ball, 0.5, 0.07, 0.0, [0.06, 0.06, 0.06]),
        ]);
        let q = std::f64::consts::FRAC_PI_2;
        // Across the box's width with 1 cm of margin: clear.
        assert_eq!(w.check_move(&tool(0.5, 0.0, 0.12, q), &tool(0.5, 0.0, 0.02, q), 0.06), None);
        // Opened too narrow: a finger lands on the box.
        let (f, what) = w.check_move(&tool(0.5, 0.0, 0.12, q), &tool(0.5, 0.0, 0.02, q), 0.04).unwrap();
        assert!(what.contains("box") && f > 0.5, "{what} {f}");
        // Along its length, wide open: the finger meets the ball beside it.
        let (_, what) = w.check_move(&tool(0.5, 0.0, 0.12, q), &tool(0.5, 0.0, 0.02, q), 0.085).unwrap();
        assert!(what.contains("ball"), "{what}");
        let (_, what) = w.check_move(&tool(0.3, 0.0, 0.12, 0.0), &tool(0.3, 0.0, -0.01, 0.0), 0.06).unwrap();
        assert_eq!(what, "the table");
    }
}
