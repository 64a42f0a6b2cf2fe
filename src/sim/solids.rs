//! Ray intersection with the few solids scene objects are built from, in the base frame.
//! Every solid also reports a bounding sphere, which the renderer projects to cull pixels.

use nalgebra::Vector3;

type V3 = Vector3<f64>;

/// Closest forward hit of a ray.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    pub t: f64,
    /// Unit outward normal of the surface the ray met (facing the ray).
    pub normal: V3,
    /// The ray looks into a cavity (a cup's or a bowl's inside): shaded darker.
    pub inside: bool,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Solid {
    Sphere {
        c: V3,
        r: f64,
    },
    /// Vertical cylinder (axis along base z) from `z0` to `z1`. `inner` > 0 hollows it from
    /// the top down to `z0 + floor` (a cup).
    Cylinder {
        x: f64,
        y: f64,
        r: f64,
        z0: f64,
        z1: f64,
        inner: f64,
        floor: f64,
    },
    /// A box of half extents `half` (local x, y, z) turned by `yaw` about base z.
    Cuboid {
        c: V3,
        half: V3,
        yaw: f64,
    },
    /// All points within `r` of the segment a–b.
    Capsule {
        a: V3,
        b: V3,
        r: f64,
    },
    /// Ellipsoid of semi-axes `radii` (local x, y, z) turned by `yaw` about base z.
    Ellipsoid {
        c: V3,
        radii: V3,
        yaw: f64,
    },
    /// A thin spherical bowl: the part of the sphere (c, r) below `rim_z`, open at the top.
    Bowl {
        c: V3,
        r: f64,
        rim_z: f64,
    },
}

fn rotate_z(v: &V3, yaw: f64) -> V3 {
    let (s, c) = yaw.sin_cos();
    V3::new(c * v.x - s * v.y, s * v.x + c * v.y, v.z)
}

/// Both roots of |o + t d − c|² = r² (t0 ≤ t1).
fn sphere_roots(o: &V3, d: &V3, c: &V3, r: f64) -> Option<(f64, f64)> {
    let oc = o - c;
    let b = oc.dot(d);
    let a = d.norm_squared();
    let cc = oc.norm_squared() - r * r;
    let disc = b * b - a * cc;
    if disc < 0.0 {
        return None;
    }
    let s = disc.sqrt();
    Some(((-b - s) / a, (-b + s) / a))
}

const EPS: f64 = 1e-9;

impl Solid {
    /// Centre and radius of a sphere containing the solid.
    pub fn bounds(&self) -> (V3, f64) {
        match self {
            Solid::Sphere { c, r } => (*c, *r),
            Solid::Cylinder { x, y, r, z0, z1, .. } => {
                let h = (z1 - z0) / 2.0;
                (V3::new(*x, *y, (z0 + z1) / 2.0), (r * r + h * h).sqrt())
            }
            Solid::Cuboid { c, half, .. } => (*c, half.norm()),
            Solid::Capsule { a, b, r } => ((a + b) / 2.0, (b - a).norm() / 2.0 + r),
            Solid::Ellipsoid { c, radii, .. } => (*c, radii.max()),
            Solid::Bowl { c, r, .. } => (*c, *r),
        }
    }

    /// Lowest point of the solid (base z).
    pub fn min_z(&self) -> f64 {
        match self {
            Solid::Sphere { c, r } => c.z - r,
            Solid::Cylinder { z0, .. } => *z0,
            Solid::Cuboid { c, half, .. } => c.z - half.z,
            Solid::Capsule { a, b, r } => a.z.min(b.z) - r,
            Solid::Ellipsoid { c, radii, .. } => c.z - radii.z,
            Solid::Bowl { c, r, .. } => c.z - r,
        }
    }

    /// The point lies inside the material (a cup's or bowl's cavity is free space).
    pub fn contains(&self, p: &V3) -> bool {
        match self {
            Solid::Sphere { c, r } => (p - c).norm_squared() < r * r,
            Solid::Cylinder { x, y, r, z0, z1, inner, floor } => {
                let rr = (p.x - x).powi(2) + (p.y - y).powi(2);
                if rr >= r * r || p.z <= *z0 || p.z >= *z1 {
                    return false;
                }
                !(rr < inner * inner && p.z > z0 + floor)
            }
            Solid::Cuboid { c, half, yaw } => {
                let l = rotate_z(&(p - c), -yaw);
                l.x.abs() < half.x && l.y.abs() < half.y && l.z.abs() < half.z
            }
            Solid::Capsule { a, b, r } => {
                let ba = b - a;
                let s = ((p - a).dot(&ba) / ba.norm_squared()).clamp(0.0, 1.0);
                (p - (a + ba * s)).norm_squared() < r * r
            }
            Solid::Ellipsoid { c, radii, yaw } => rotate_z(&(p - c), -yaw).component_div(radii).norm_squared() < 1.0,
            // A 3 mm wall.
            Solid::Bowl { c, r, rim_z } => p.z <= *rim_z && ((p - c).norm() - r).abs() < 0.003,
        }
    }

    /// The first hit with t in (EPS, t_max) of the ray o + t·d.
    pub fn hit(&self, o: &V3, d: &V3, t_max: f64) -> Option<Hit> {
        let h = match self {
            Solid::Sphere { c, r } => {
                let (t0, t1) = sphere_roots(o, d, c, *r)?;
                let t = if t0 > EPS { t0 } else { t1 };
                (t > EPS).then(|| Hit { t, normal: (o + d * t - c) / *r, inside: false })
            }
            Solid::Cylinder { x, y, r, z0, z1, inner, floor } => {
                cylinder_hit(o, d, *x, *y, *r, *z0, *z1, *inner, *floor)
            }
            Solid::Cuboid { c, half, yaw } => {
                let lo = rotate_z(&(o - c), -yaw);
                let ld = rotate_z(d, -yaw);
                let (mut tn, mut tf, mut axis) = (f64::NEG_INFINITY, f64::INFINITY, 0usize);
                for i in 0..3 {
                    if ld[i].abs() < 1e-15 {
                        if lo[i].abs() > half[i] {
                            return None;
                        }
                        continue;
                    }
                    let (mut a, mut b) = ((-half[i] - lo[i]) / ld[i], (half[i] - lo[i]) / ld[i]);
                    if a > b {
                        std::mem::swap(&mut a, &mut b);
                    }
                    if a > tn {
                        tn = a;
                        axis = i;
                    }
                    tf = tf.min(b);
                }
                if tn > tf || tn <= EPS {
                    return None;
                }
                let mut n = V3::zeros();
                n[axis] = -ld[axis].signum();
                Some(Hit { t: tn, normal: rotate_z(&n, *yaw), inside: false })
            }
            Solid::Capsule { a, b, r } => capsule_hit(o, d, a, b, *r),
            Solid::Ellipsoid { c, radii, yaw } => {
                let lo = rotate_z(&(o - c), -yaw).component_div(radii);
                let ld = rotate_z(d, -yaw).component_div(radii);
                let (t0, _) = sphere_roots(&lo, &ld, &V3::zeros(), 1.0)?;
                if t0 <= EPS {
                    return None;
                }
                let p = lo + ld * t0;
                let n = rotate_z(&p.component_div(radii).component_div(radii), *yaw).normalize();
                Some(Hit { t: t0, normal: n, inside: false })
            }
            Solid::Bowl { c, r, rim_z } => {
                let (t0, t1) = sphere_roots(o, d, c, *r)?;
                let p0 = o + d * t0;
                if t0 > EPS && p0.z <= *rim_z {
                    Some(Hit { t: t0, normal: (p0 - c) / *r, inside: false })
                } else {
                    let p1 = o + d * t1;
                    (t1 > EPS && p1.z <= *rim_z).then(|| Hit { t: t1, normal: -(p1 - c) / *r, inside: true })
                }
            }
        }?;
        (h.t < t_max).then_some(h)
    }
}

#[allow(clippy::too_many_arguments)]
fn cylinder_hit(o: &V3, d: &V3, x: f64, y: f64, r: f64, z0: f64, z1: f64, inner: f64, floor: f64) -> Option<Hit> {
    let (ox, oy) = (o.x - x, o.y - y);
    let mut best: Option<Hit> = None;
    let mut take = |t: f64, n: V3, inside: bool| {
        if t > EPS && best.is_none_or(|b| t < b.t) {
            best = Some(Hit { t, normal: n, inside });
        }
    };
    // Side: the nearer root of the infinite cylinder, within the height.
    let a = d.x * d.x + d.y * d.y;
    if a > 1e-18 {
        let b = ox * d.x + oy * d.y;
        let c = ox * ox + oy * oy - r * r;
        let disc = b * b - a * c;
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / a;
            let z = o.z + d.z * t;
            if (z0..=z1).contains(&z) {
                take(t, V3::new(ox + d.x * t, oy + d.y * t, 0.0) / r, false);
            }
        }
    }
    // Caps: the top (an annulus when hollow) and the bottom.
    if d.z.abs() > 1e-15 {
        for (zc, nz) in [(z1, 1.0), (z0, -1.0)] {
            let t = (zc - o.z) / d.z;
            let (px, py) = (ox + d.x * t, oy + d.y * t);
            let rr = px * px + py * py;
            if rr <= r * r && (nz < 0.0 || rr >= inner * inner) {
                take(t, V3::new(0.0, 0.0, nz), false);
            }
        }
    }
    // Inside a hollow cylinder: the ray enters through the opening, then meets the inner
    // wall (the far root of the inner cylinder) or the floor.
    if inner > 0.0 && d.z < 0.0 {
        let t_top = (z1 - o.z) / d.z;
        let (px, py) = (ox + d.x * t_top, oy + d.y * t_top);
        if px * px + py * py < inner * inner && best.is_none_or(|b| t_top < b.t) {
            let zf = z0 + floor;
            let t_floor = (zf - o.z) / d.z;
            let mut t_hit = t_floor;
            let mut n = V3::new(0.0, 0.0, 1.0);
            if a > 1e-18 {
                let b = ox * d.x + oy * d.y;
                let c = ox * ox + oy * oy - inner * inner;
                let disc = b * b - a * c;
                if disc >= 0.0 {
                    let t = (-b + disc.sqrt()) / a;
                    if t > t_top && t < t_floor {
                        t_hit = t;
                        n = -V3::new(ox + d.x * t, oy + d.y * t, 0.0) / inner;
                    }
                }
            }
            best = Some(Hit { t: t_hit, normal: n, inside: true });
        }
    }
    best
}

fn capsule_hit(o: &V3, d: &V3, a: &V3, b: &V3, r: f64) -> Option<Hit> {
    // Ray against the cylinder part, then the two end spheres; keep the nearest.
    let ba = b - a;
    let oa = o - a;
    let baba = ba.dot(&ba);
    let bard = ba.dot(d);
    let baoa = ba.dot(&oa);
    let rdoa = d.dot(&oa);
    let oaoa = oa.dot(&oa);
    let dd = d.dot(d);
    let qa = baba * dd - bard * bard;
    let qb = baba * rdoa - baoa * bard;
    let qc = baba * oaoa - baoa * baoa - r * r * baba;
    let mut best: Option<f64> = None;
    if qa.abs() > 1e-18 {
        let h = qb * qb - qa * qc;
        if h >= 0.0 {
            let t = (-qb - h.sqrt()) / qa;
            let y = baoa + t * bard;
            if y > 0.0 && y < baba && t > EPS {
                best = Some(t);
            }
        }
    }
    for c in [a, b] {
        if let Some((t0, _)) = sphere_roots(o, d, c, r) {
            if t0 > EPS && best.is_none_or(|bt| t0 < bt) {
                best = Some(t0);
            }
        }
    }
    let t = best?;
    let p = o + d * t;
    let s = ((p - a).dot(&ba) / baba).clamp(0.0, 1.0);
    Some(Hit { t, normal: (p - (a + ba * s)) / r, inside: false })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn down(x: f64, y: f64) -> (V3, V3) {
        (V3::new(x, y, 1.0), V3::new(0.0, 0.0, -1.0))
    }

    #[test]
    fn top_down_rays_meet_the_tops() {
        let (o, d) = down(0.01, 0.0);
        let s = Solid::Sphere { c: V3::new(0.0, 0.0, 0.03), r: 0.03 };
        let h = s.hit(&o, &d, 10.0).unwrap();
        assert!((o.z - h.t - (0.03 + (0.03f64.powi(2) - 0.0001).sqrt())).abs() < 1e-12);
        let b = Solid::Cuboid { c: V3::new(0.0, 0.0, 0.02), half: V3::new(0.05, 0.02, 0.02), yaw: 0.5 };
        let h = b.hit(&o, &d, 10.0).unwrap();
        assert!((1.0 - h.t - 0.04).abs() < 1e-12 && (h.normal.z - 1.0).abs() < 1e-12);
        let c = Solid::Capsule { a: V3::new(-0.05, 0.0, 0.01), b: V3::new(0.05, 0.0, 0.01), r: 0.01 };
        assert!((1.0 - c.hit(&o, &d, 10.0).unwrap().t - 0.02).abs() < 1e-12);
        assert!(c.hit(&V3::new(0.0, 0.02, 1.0), &d, 10.0).is_none());
        let e = Solid::Ellipsoid { c: V3::new(0.0, 0.0, 0.0), radii: V3::new(0.1, 0.02, 0.03), yaw: 0.0 };
        assert!((1.0 - e.hit(&V3::new(0.0, 0.0, 1.0), &d, 10.0).unwrap().t - 0.03).abs() < 1e-12);
    }

    #[test]
    fn a_cup_is_hollow_and_a_bowl_open() {
        let cup = Solid::Cylinder { x: 0.0, y: 0.0, r: 0.04, z0: 0.0, z1: 0.09, inner: 0.036, floor: 0.006 };
        let (o, d) = down(0.0, 0.0);
        let h = cup.hit(&o, &d, 10.0).unwrap();
        assert!(h.inside && (1.0 - h.t - 0.006).abs() < 1e-12, "{h:?}");
        let h = cup.hit(&V3::new(0.038, 0.0, 1.0), &d, 10.0).unwrap();
        assert!(!h.inside && (1.0 - h.t - 0.09).abs() < 1e-12, "the rim");
        // A slanted ray into the cup meets the inner wall.
        let o2 = V3::new(-0.1, 0.0, 0.2);
        let d2 = (V3::new(0.0, 0.0, 0.06) - o2).normalize();
        let h = cup.hit(&o2, &d2, 10.0).unwrap();
        assert!(h.inside && h.normal.x < 0.0, "{h:?}");
        let bowl = Solid::Bowl { c: V3::new(0.0, 0.0, 0.04), r: 0.04, rim_z: 0.04 };
        let h = bowl.hit(&o, &d, 10.0).unwrap();
        assert!(h.inside && (1.0 - h.t).abs() < 1e-12);
        // From the side below the rim: the outside.
        let h = bowl.hit(&V3::new(-1.0, 0.0, 0.02), &V3::new(1.0, 0.0, 0.0), 10.0).unwrap();
        assert!(!h.inside && h.normal.x < 0.0);
    }
}
