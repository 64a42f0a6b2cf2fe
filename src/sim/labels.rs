//! Ground truth in working-image pixels: an object's visible box and its grasp rectangles.
//!
//! Grasp rectangles are the exact image of a base-frame grasp under graspd's own
//! geometry: the centre, both ends of the opening and both ends of the jaw are projected
//! (with distortion) from the configured grasp plane, `table_z_m + object_height_m`, the
//! plane pixel → pose intersects rays with. Fed back through
//! [`crate::geometry::Geometry::grasp_from_working`], a label gives the object's true
//! (x, y), opening yaw and width.

use nalgebra::Vector3;

use super::render::{RenderOutput, Renderer, View};
use super::scene::GraspSpec;
use crate::geometry::WorkingImageMap;
use crate::grasp::GraspRect;

/// For every scene object: the inclusive working-pixel extent (x1, y1, x2, y2) of what is
/// visible of it, as VCoT takes a box from a mask, and the mask's pixel count. A working
/// pixel belongs to the object when the camera pixel at its centre does.
pub fn working_boxes(out: &RenderOutput, map: &WorkingImageMap, n_objects: usize) -> Vec<Option<([u32; 4], u32)>> {
    let (w, h) = (out.rgb.width(), out.rgb.height());
    let mut acc = vec![(u32::MAX, u32::MAX, 0u32, 0u32, 0u32); n_objects];
    for j in 0..map.working {
        let (_, v) = map.working_to_camera(0.0, j as f64);
        let v = (v + 0.5).floor().clamp(0.0, (h - 1) as f64) as u32;
        for i in 0..map.working {
            let (u, _) = map.working_to_camera(i as f64, 0.0);
            let u = (u + 0.5).floor().clamp(0.0, (w - 1) as f64) as u32;
            let id = out.id_at(u, v) as usize;
            if id == 0 || id > n_objects {
                continue;
            }
            let a = &mut acc[id - 1];
            *a = (a.0.min(i), a.1.min(j), a.2.max(i), a.3.max(j), a.4 + 1);
        }
    }
    acc.into_iter().map(|(x1, y1, x2, y2, n)| (n > 0).then_some(([x1, y1, x2, y2], n))).collect()
}

/// [`working_boxes`] of one object.
pub fn working_box(out: &RenderOutput, map: &WorkingImageMap, k: usize) -> Option<([u32; 4], u32)> {
    working_boxes(out, map, k + 1)[k]
}

/// A base-frame grasp → its rectangle in working-image pixels (θ in [0, 180)), projected
/// from the plane z = `plane_z`; `jaw_m` is the finger pad size (the rectangle's h).
pub fn grasp_rect(
    renderer: &Renderer,
    view: &View,
    map: &WorkingImageMap,
    g: &GraspSpec,
    plane_z: f64,
    jaw_m: f64,
) -> Option<GraspRect> {
    let (s, c) = g.yaw.sin_cos();
    let px = |dx: f64, dy: f64| {
        let p = renderer.project(view, &Vector3::new(g.x + dx, g.y + dy, plane_z))?;
        Some(map.camera_to_working(p.x, p.y))
    };
    let centre = px(0.0, 0.0)?;
    let (hw, hj) = (g.width_m / 2.0, jaw_m / 2.0);
    let (a, b) = (px(c * hw, s * hw)?, px(-c * hw, -s * hw)?);
    let (ja, jb) = (px(-s * hj, c * hj)?, px(s * hj, -c * hj)?);
    let (dx, dy) = (a.0 - b.0, a.1 - b.1);
    let theta = dy.atan2(dx).to_degrees().rem_euclid(180.0);
    Some(GraspRect {
        x: centre.0,
        y: centre.1,
        w: dx.hypot(dy),
        h: (ja.0 - jb.0).hypot(ja.1 - jb.1),
        theta_deg: if theta >= 180.0 { 0.0 } else { theta },
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::geometry::frames::{rot_x, rot_z};
    use crate::geometry::{pixel_to_pose, Distortion, Intrinsics, PixelToPoseOptions, Pose, RoiSpec};
    use crate::sim::scene::{Kind, Scene, SceneObject};

    /// A small camera with the firmware's lens distortion (tests stay fast in debug builds).
    pub(crate) fn small_camera() -> Intrinsics {
        Intrinsics {
            width: 160,
            height: 120,
            fx: 138.6,
            fy: 138.5,
            cx: 79.9,
            cy: 60.3,
            skew: 0.0,
            dist: Distortion { k1: -0.0412, k2: 0.0871, p1: 0.00031, p2: -0.00027, k3: -0.0395 },
        }
    }

    /// Looking down from 40 cm, tilted 15°, at (0.45, 0).
    pub(crate) fn tilted_view() -> View {
        View {
            base_t_camera: Pose::from_parts(
                rot_z(0.3) * rot_x(std::f64::consts::PI - 0.26),
                Vector3::new(0.40, 0.0, 0.40),
            ),
        }
    }

    pub(crate) fn one_object(kind: Kind, x: f64, y: f64, yaw_deg: f64, size_m: [f64; 3]) -> Scene {
        Scene {
            objects: vec![SceneObject { kind, colour: "red".into(), rgb: None, x, y, yaw_deg, size_m, lift_m: 0.0 }],
            ..Scene::empty(0.0)
        }
    }

    #[test]
    fn labels_map_back_onto_the_true_grasp_through_graspds_geometry() {
        let intr = small_camera();
        let r = Renderer::new(&intr, &Default::default());
        let view = tilted_view();
        let map = WorkingImageMap::new(RoiSpec::TopLeft, 160, 120, 104).unwrap();
        let opts = PixelToPoseOptions { object_height_m: 0.04, grasp_depth_m: 0.02, ..Default::default() };
        for (kind, size) in
            [(Kind::Box, [0.1, 0.05, 0.05]), (Kind::Banana, [0.15, 0.035, 0.035]), (Kind::Cup, [0.08, 0.08, 0.09])]
        {
            let o = one_object(kind, 0.41, -0.03, 35.0, size).objects.remove(0);
            for g in o.grasps() {
                let px = grasp_rect(&r, &view, &map, &g, 0.04, 0.022).unwrap();
                assert!((0.0..180.0).contains(&px.theta_deg));
                let pose = pixel_to_pose(&intr, &view.base_t_camera, &map.grasp_to_camera(&px), &opts, 0.0).unwrap();
                let (e_x, e_y) = (pose.position.p.x - g.x, pose.position.p.y - g.y);
                assert!(e_x.hypot(e_y) < 1e-6, "{kind:?}: position error {e_x} {e_y}");
                let dyaw = (pose.opening_yaw_rad - g.yaw).rem_euclid(std::f64::consts::PI);
                assert!(
                    dyaw.min(std::f64::consts::PI - dyaw) < 1e-3,
                    "{kind:?}: yaw {} vs {}",
                    pose.opening_yaw_rad,
                    g.yaw
                );
                // Width: the two ends project from the plane exactly; only the centre's
                // perspective shift separates them from pixel → pose's end points.
                assert!((pose.width_m - g.width_m).abs() < 2e-3, "{kind:?}: width {} vs {}", pose.width_m, g.width_m);
            }
        }
    }

    #[test]
    fn the_object_is_drawn_where_the_camera_model_projects_it() {
        let intr = small_camera();
        let r = Renderer::new(&intr, &Default::default());
        let view = tilted_view();
        let map = WorkingImageMap::new(RoiSpec::TopLeft, 160, 120, 104).unwrap();
        let scene = one_object(Kind::Box, 0.44, 0.02, 20.0, [0.08, 0.05, 0.04]);
        let out = r.render(&scene, &view, None);
        let top = r.project(&view, &Vector3::new(0.44, 0.02, 0.04)).unwrap();
        assert_eq!(out.id_at(top.x.round() as u32, top.y.round() as u32), 1);
        let off = r.project(&view, &Vector3::new(0.44 + 0.1, 0.02, 0.0)).unwrap();
        assert_eq!(out.id_at(off.x.round() as u32, off.y.round() as u32), 0);
        assert!((out.visible_fraction(0) - 1.0).abs() < 1e-12);
        let (b, n) = working_box(&out, &map, 0).unwrap();
        let (wx, wy) = map.camera_to_working(top.x, top.y);
        assert!(
            b[0] as f64 <= wx && wx <= b[2] as f64 && b[1] as f64 <= wy && wy <= b[3] as f64 && n > 50,
            "{b:?} {wx} {wy}"
        );
        // Deterministic to the bit.
        assert_eq!(r.render(&scene, &view, None).rgb.as_raw(), out.rgb.as_raw());
    }

    #[test]
    fn an_object_in_front_hides_part_of_another() {
        let intr = small_camera();
        let r = Renderer::new(&intr, &Default::default());
        // A low box, and a tall pillar between it and the tilted camera.
        let mut scene = one_object(Kind::Box, 0.46, 0.0, 0.0, [0.06, 0.05, 0.03]);
        let view =
            View { base_t_camera: Pose::from_parts(rot_x(std::f64::consts::PI - 0.5), Vector3::new(0.46, 0.2, 0.35)) };
        scene.objects.push(SceneObject {
            kind: Kind::Pillar,
            colour: "grey".into(),
            rgb: None,
            x: 0.46,
            y: 0.05,
            yaw_deg: 0.0,
            size_m: [0.04, 0.04, 0.12],
            lift_m: 0.0,
        });
        let out = r.render(&scene, &view, None);
        let f = out.visible_fraction(0);
        assert!(f > 0.0 && f < 0.95, "visible fraction {f}");
        assert!((out.visible_fraction(1) - 1.0).abs() < 1e-12);
    }
}
