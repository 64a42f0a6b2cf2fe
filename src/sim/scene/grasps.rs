//! How a graspable object is taken: grasp specs across its narrow side (several angles
//! for round kinds, several points along the long axis for elongated ones).

use std::f64::consts::PI;

use super::kinds::Kind;
use super::object::SceneObject;

/// How a graspable object is taken: the opening axis and width at a point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraspSpec {
    /// Base-frame grasp centre (x, y).
    pub x: f64,
    pub y: f64,
    /// Yaw of the opening axis about base z, radians.
    pub yaw: f64,
    /// Object width across the jaws, metres.
    pub width_m: f64,
}

impl SceneObject {
    /// Grasps across the object's narrow side: several angles for round objects, several
    /// points along the long axis for elongated ones. Empty for distractors.
    pub fn grasps(&self) -> Vec<GraspSpec> {
        let [l, w, _] = self.size_m;
        let yaw = self.yaw();
        let at = |lx: f64, ly: f64, gyaw: f64, width: f64| {
            let (x, y) = self.to_base(lx, ly);
            GraspSpec { x, y, yaw: gyaw, width_m: width }
        };
        match self.kind {
            k if k.is_round() => (0..6).map(|i| at(0.0, 0.0, yaw + i as f64 * PI / 6.0, l)).collect(),
            Kind::Box => {
                // Across the width at three points along the length; across the length
                // too when it also fits the gripper.
                let mut g: Vec<GraspSpec> =
                    [-0.25, 0.0, 0.25].iter().map(|&f| at(f * l, 0.0, yaw + PI / 2.0, w)).collect();
                if l <= 0.075 {
                    g.push(at(0.0, 0.0, yaw, l));
                }
                g
            }
            Kind::Marker => [-0.3, -0.1, 0.1, 0.3].iter().map(|&f| at(f * l, 0.0, yaw + PI / 2.0, w)).collect(),
            Kind::Banana => {
                let p = self.banana_spine();
                // Across the centre line at the three inner points of the spine's
                // segments (tangent from the neighbours).
                [(0usize, 1usize), (1, 2), (2, 3)]
                    .iter()
                    .map(|&(i, j)| {
                        let (mx, my) = ((p[i].0 + p[j].0) / 2.0, (p[i].1 + p[j].1) / 2.0);
                        let tangent = (p[j].1 - p[i].1).atan2(p[j].0 - p[i].0);
                        at(mx, my, yaw + tangent + PI / 2.0, w)
                    })
                    .collect()
            }
            _ => Vec::new(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::scene::TARGET_KINDS;
    use crate::sim::Rng;

    #[test]
    fn targets_fit_the_gripper_and_grasps_cross_the_narrow_side() {
        let mut rng = Rng::new(3);
        for k in TARGET_KINDS {
            for _ in 0..50 {
                let s = k.random_size(&mut rng);
                assert!(s[0].min(s[1]) <= 0.075, "{k:?} {s:?}");
                let o = SceneObject {
                    kind: k,
                    colour: "red".into(),
                    rgb: None,
                    x: 0.4,
                    y: 0.0,
                    yaw_deg: 30.0,
                    size_m: s,
                    lift_m: 0.0,
                };
                let g = o.grasps();
                assert!(g.len() >= 3, "{k:?}");
                assert!(g.iter().all(|g| g.width_m <= 0.085 && g.width_m > 0.0));
            }
        }
        // An elongated box: opening across its width (perpendicular to its yaw).
        let b = SceneObject {
            kind: Kind::Box,
            colour: "red".into(),
            rgb: None,
            x: 0.4,
            y: 0.0,
            yaw_deg: 30.0,
            size_m: [0.1, 0.05, 0.05],
            lift_m: 0.0,
        };
        assert!(b.grasps().iter().all(|g| ((g.yaw - b.yaw()).abs() - PI / 2.0).abs() < 1e-12 && g.width_m == 0.05));
    }
}
