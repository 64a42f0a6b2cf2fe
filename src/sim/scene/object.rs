//! One object on the table: its file form, its albedo and names, its plan-view footprint
//! (and the overlap test between two), and the solids that draw it.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::colours::colour_by_name;
use super::kinds::Kind;
use crate::sim::solids::Solid;

/// One object on the table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneObject {
    pub kind: Kind,
    /// Colour name (the word a prompt uses).
    pub colour: String,
    /// sRGB albedo; default: the colour's nominal value.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rgb: Option<[u8; 3]>,
    /// Base-frame position of the object's centre on the table, metres.
    pub x: f64,
    pub y: f64,
    /// Yaw of the object's long axis about base z, degrees.
    #[serde(default)]
    pub yaw_deg: f64,
    /// `[length, width, height]`, metres.
    pub size_m: [f64; 3],
    /// Height of the object's bottom above the table (when carried by the gripper), metres.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub lift_m: f64,
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// How a solid is coloured: the object's albedo times a factor, or a fixed colour
/// (a can's lid, a marker's barrel).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Paint {
    Albedo(f64),
    Fixed([u8; 3]),
}

impl SceneObject {
    pub fn albedo(&self) -> [u8; 3] {
        self.rgb.or_else(|| colour_by_name(&self.colour).map(|c| c.rgb)).unwrap_or([128, 128, 128])
    }

    pub fn yaw(&self) -> f64 {
        self.yaw_deg.to_radians()
    }

    /// The prompt's full name: "red cup".
    pub fn full_name(&self) -> String {
        format!("{} {}", self.colour, self.kind.name())
    }

    /// Half extents of the plan-view footprint in the object frame.
    pub fn footprint_half(&self) -> (f64, f64) {
        let [l, w, _] = self.size_m;
        match self.kind {
            Kind::Banana => (l / 2.0 + w / 2.0, 0.25 * l / 2.0 + w / 2.0 + 0.002),
            Kind::Cross => (l / 2.0, l / 2.0),
            _ => (l / 2.0, w / 2.0),
        }
    }

    /// Height of the object's top above the table.
    pub fn height(&self) -> f64 {
        self.size_m[2]
    }

    /// Points along a banana's centre line (object frame, x along the chord).
    pub(super) fn banana_spine(&self) -> [(f64, f64); 4] {
        let [l, _, _] = self.size_m;
        let s = 0.25 * l; // sagitta of the bend
        let mut p = [(0.0, 0.0); 4];
        for (i, q) in p.iter_mut().enumerate() {
            let u = -0.5 + i as f64 / 3.0;
            *q = (u * l, s * (1.0 - 4.0 * u * u) - s / 2.0);
        }
        p
    }

    pub(super) fn to_base(&self, lx: f64, ly: f64) -> (f64, f64) {
        let (s, c) = self.yaw().sin_cos();
        (self.x + c * lx - s * ly, self.y + s * lx + c * ly)
    }

    /// The solids that draw the object, each with its paint.
    pub fn solids(&self, table_z: f64) -> Vec<(Solid, Paint)> {
        let [l, w, h] = self.size_m;
        let (x, y, yaw, z) = (self.x, self.y, self.yaw(), table_z + self.lift_m);
        let v = Vector3::new;
        match self.kind {
            Kind::Cup => vec![(
                Solid::Cylinder { x, y, r: l / 2.0, z0: z, z1: z + h, inner: l / 2.0 - 0.004, floor: 0.006 },
                Paint::Albedo(1.0),
            )],
            Kind::Can => vec![
                (
                    Solid::Cylinder { x, y, r: l / 2.0, z0: z, z1: z + h - 0.004, inner: 0.0, floor: 0.0 },
                    Paint::Albedo(1.0),
                ),
                // A silver lid.
                (
                    Solid::Cylinder { x, y, r: l / 2.0 * 0.92, z0: z + h - 0.004, z1: z + h, inner: 0.0, floor: 0.0 },
                    Paint::Fixed([188, 190, 196]),
                ),
            ],
            Kind::Bottle => vec![
                (
                    Solid::Cylinder { x, y, r: l / 2.0, z0: z, z1: z + 0.68 * h, inner: 0.0, floor: 0.0 },
                    Paint::Albedo(1.0),
                ),
                (
                    Solid::Ellipsoid { c: v(x, y, z + 0.68 * h), radii: v(l / 2.0, l / 2.0, 0.12 * h), yaw: 0.0 },
                    Paint::Albedo(1.0),
                ),
                (
                    Solid::Cylinder { x, y, r: l * 0.2, z0: z + 0.68 * h, z1: z + h, inner: 0.0, floor: 0.0 },
                    Paint::Albedo(0.85),
                ),
            ],
            Kind::Ball => vec![(Solid::Sphere { c: v(x, y, z + l / 2.0), r: l / 2.0 }, Paint::Albedo(1.0))],
            Kind::Box | Kind::Book => vec![(
                Solid::Cuboid { c: v(x, y, z + h / 2.0), half: v(l / 2.0, w / 2.0, h / 2.0), yaw },
                Paint::Albedo(1.0),
            )],
            Kind::Banana => {
                let r = w / 2.0;
                let p = self.banana_spine();
                let pts: Vec<Vector3<f64>> = p
                    .iter()
                    .map(|&(lx, ly)| {
                        let (bx, by) = self.to_base(lx, ly);
                        v(bx, by, z + r)
                    })
                    .collect();
                let mut s: Vec<(Solid, Paint)> =
                    pts.windows(2).map(|q| (Solid::Capsule { a: q[0], b: q[1], r }, Paint::Albedo(1.0))).collect();
                // Dark tips.
                s.push((Solid::Sphere { c: pts[0], r: r * 1.02 }, Paint::Albedo(0.35)));
                s
            }
            Kind::Bowl => {
                let r = l / 2.0;
                let cz = z + 0.45 * l - 0.0 * r;
                vec![(Solid::Bowl { c: v(x, y, cz), r, rim_z: cz }, Paint::Albedo(1.0))]
            }
            Kind::Marker => {
                let r = w / 2.0;
                let (ax, ay) = self.to_base(-l / 2.0 + r, 0.0);
                let (bx, by) = self.to_base(l / 2.0 - r, 0.0);
                let (cx, cy) = self.to_base(l / 2.0 - r - 0.25 * l, 0.0);
                vec![
                    // Body (the named colour) and a white barrel.
                    (Solid::Capsule { a: v(cx, cy, z + r), b: v(bx, by, z + r), r }, Paint::Albedo(1.0)),
                    (
                        Solid::Capsule { a: v(ax, ay, z + r), b: v(cx, cy, z + r), r: r * 0.97 },
                        Paint::Fixed([236, 236, 232]),
                    ),
                ]
            }
            Kind::Plate => vec![(
                Solid::Cylinder { x, y, r: l / 2.0, z0: z, z1: z + h, inner: 0.0, floor: 0.0 },
                Paint::Albedo(1.0),
            )],
            Kind::Pillar => vec![(
                Solid::Cylinder { x, y, r: l / 2.0, z0: z, z1: z + h, inner: 0.0, floor: 0.0 },
                Paint::Albedo(1.0),
            )],
            Kind::Egg => vec![(
                Solid::Ellipsoid { c: v(x, y, z + h / 2.0), radii: v(l / 2.0, w / 2.0, h / 2.0), yaw },
                Paint::Albedo(1.0),
            )],
            Kind::Cross => vec![
                (
                    Solid::Cuboid { c: v(x, y, z + h / 2.0), half: v(l / 2.0, w / 2.0, h / 2.0), yaw },
                    Paint::Albedo(1.0),
                ),
                (
                    Solid::Cuboid { c: v(x, y, z + h / 2.0), half: v(w / 2.0, l / 2.0, h / 2.0), yaw },
                    Paint::Albedo(0.9),
                ),
            ],
            Kind::Dome => {
                vec![(Solid::Ellipsoid { c: v(x, y, z), radii: v(l / 2.0, l / 2.0, h), yaw: 0.0 }, Paint::Albedo(1.0))]
            }
        }
    }
}

/// Plan-view footprints overlap (separating-axis test on the two rectangles, plus a
/// clearance).
pub fn footprints_overlap(a: &SceneObject, b: &SceneObject, clearance: f64) -> bool {
    let rect = |o: &SceneObject| {
        let (hx, hy) = o.footprint_half();
        let (s, c) = o.yaw().sin_cos();
        ((o.x, o.y), [(c, s), (-s, c)], [hx + clearance / 2.0, hy + clearance / 2.0])
    };
    let (ca, aa, ha) = rect(a);
    let (cb, ab, hb) = rect(b);
    let d = (cb.0 - ca.0, cb.1 - ca.1);
    for axis in aa.iter().chain(ab.iter()) {
        let proj = |ax: &[(f64, f64); 2], h: &[f64; 2]| {
            h[0] * (ax[0].0 * axis.0 + ax[0].1 * axis.1).abs() + h[1] * (ax[1].0 * axis.0 + ax[1].1 * axis.1).abs()
        };
        if (d.0 * axis.0 + d.1 * axis.1).abs() > proj(&aa, &ha) + proj(&ab, &hb) {
            return false;
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn footprint_overlap() {
        let a = SceneObject {
            kind: Kind::Box,
            colour: "red".into(),
            rgb: None,
            x: 0.0,
            y: 0.0,
            yaw_deg: 0.0,
            size_m: [0.1, 0.02, 0.05],
            lift_m: 0.0,
        };
        let mut b = a.clone();
        b.y = 0.03;
        assert!(!footprints_overlap(&a, &b, 0.0));
        b.yaw_deg = 90.0;
        assert!(footprints_overlap(&a, &b, 0.0));
    }
}
