//! The renderer: one ray per pixel through graspd's own camera model.
//!
//! A pixel's ray is the *undistorted* direction of its centre (the same
//! [`Intrinsics::undistort`] that pixel → pose uses), so a point drawn at pixel p is
//! exactly where [`Intrinsics::project`] puts it, lens distortion included. The rays are
//! computed once per camera and kept. Each ray meets the table plane and the scene's
//! solids; the nearest hit is shaded (Lambert + a little specular, ambient, a hard
//! shadow from one directional light, lens vignetting and seeded sensor noise), as the
//! scene's [`super::scene::Shading`] says (light tint, gloss, tone curve, noise).

use std::f64::consts::PI;

use image::RgbImage;
use nalgebra::{Matrix3, Vector2, Vector3};

use super::scene::{Paint, Pattern, Scene, TableStyle};
use super::solids::Solid;
use crate::geometry::{Base, Camera, Intrinsics, Pose, UndistortCriteria};

type V3 = Vector3<f64>;

/// A camera for rendering: the intrinsics and the undistorted ray of every pixel centre.
pub struct Renderer {
    pub intrinsics: Intrinsics,
    /// Undistorted normalised (x′, y′) per pixel, row-major; NaN where the distortion
    /// model does not invert (such pixels are drawn black).
    rays: Vec<[f64; 2]>,
}

/// Where the camera is: its pose in the base frame.
#[derive(Debug, Clone, Copy)]
pub struct View {
    pub base_t_camera: Pose<Base, Camera>,
}

/// A rendered frame and what each pixel shows.
pub struct RenderOutput {
    pub rgb: RgbImage,
    /// Per pixel: 0 = table or background, k + 1 = scene object k.
    pub ids: Vec<u8>,
    /// Pixels where object k is the nearest surface.
    pub visible_px: Vec<u32>,
    /// Pixels whose ray meets object k at all (its unoccluded silhouette).
    pub silhouette_px: Vec<u32>,
}

impl View {
    /// A base-frame point in camera coordinates.
    pub fn to_camera(&self, p: &V3) -> V3 {
        self.base_t_camera.rotation().inverse() * (p - self.base_t_camera.translation())
    }
}

impl RenderOutput {
    pub fn id_at(&self, u: u32, v: u32) -> u8 {
        self.ids[(v * self.rgb.width() + u) as usize]
    }

    /// Fraction of object k's silhouette not hidden by other objects.
    pub fn visible_fraction(&self, k: usize) -> f64 {
        let s = self.silhouette_px.get(k).copied().unwrap_or(0);
        if s == 0 {
            0.0
        } else {
            self.visible_px[k] as f64 / s as f64
        }
    }
}

/// `Candidate::object` of an occluder (the gripper), which is no scene object.
const OCCLUDER: usize = usize::MAX;
/// A Robotiq 2F-85's and a Gen3 link's dark grey.
const GRIPPER_RGB: [u8; 3] = [58, 58, 62];

struct Candidate {
    object: usize,
    solid: Solid,
    paint: Paint,
    /// Screen-space bounds (u0, u1, v0, v1) in pixels.
    rect: [f64; 4],
    bound: (V3, f64),
}

fn hash3(a: u64, b: u64, c: u64) -> u64 {
    let mut z = a.wrapping_mul(0x9e37_79b9_7f4a_7c15)
        ^ b.wrapping_mul(0xc2b2_ae3d_27d4_eb4f)
        ^ c.wrapping_mul(0x1656_67b1_9e37_79f9);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

fn lattice(i: i64, j: i64, seed: u64) -> f64 {
    (hash3(i as u64, j as u64, seed) >> 11) as f64 / (1u64 << 53) as f64
}

/// Smooth value noise in [0, 1].
fn vnoise(x: f64, y: f64, seed: u64) -> f64 {
    let (i, j) = (x.floor(), y.floor());
    let (fx, fy) = (x - i, y - j);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let (i, j) = (i as i64, j as i64);
    let a = lattice(i, j, seed) + (lattice(i + 1, j, seed) - lattice(i, j, seed)) * sx;
    let b = lattice(i, j + 1, seed) + (lattice(i + 1, j + 1, seed) - lattice(i, j + 1, seed)) * sx;
    a + (b - a) * sy
}

fn fbm(x: f64, y: f64, seed: u64) -> f64 {
    0.5 * vnoise(x, y, seed) + 0.3 * vnoise(2.03 * x, 2.03 * y, seed + 1) + 0.2 * vnoise(4.1 * x, 4.1 * y, seed + 2)
}

fn mix(a: [u8; 3], b: [u8; 3], t: f64) -> V3 {
    let t = t.clamp(0.0, 1.0);
    V3::new(a[0] as f64, a[1] as f64, a[2] as f64) * (1.0 - t) + V3::new(b[0] as f64, b[1] as f64, b[2] as f64) * t
}

/// The table's albedo (0–255) at base-frame (x, y).
pub fn table_albedo(t: &TableStyle, x: f64, y: f64) -> V3 {
    let (s, c) = t.angle_deg.to_radians().sin_cos();
    let u = (c * x + s * y) / t.scale_m;
    let v = (-s * x + c * y) / t.scale_m;
    let seed = t.base[0] as u64 * 65_536 + t.base[1] as u64 * 256 + t.base[2] as u64;
    match t.pattern {
        Pattern::Wood => {
            let g = ((v + 2.5 * fbm(u * 0.08, v * 0.4, seed)) * PI).sin();
            mix(t.base, t.accent, (0.5 + 0.5 * g).powf(3.0) + 0.15 * vnoise(u * 3.0, v * 0.2, seed + 9))
        }
        Pattern::Laminate => {
            mix(t.base, t.accent, 0.7 * fbm(u, v, seed) + 0.3 * lattice((u * 4.0) as i64, (v * 4.0) as i64, seed))
        }
        Pattern::Mat => {
            let (fu, fv) = (u - u.floor(), v - v.floor());
            let line = fu < 0.035 || fv < 0.035;
            mix(t.base, t.accent, if line { 0.8 } else { 0.08 * vnoise(u * 6.0, v * 6.0, seed) })
        }
        Pattern::Linen => mix(
            t.base,
            t.accent,
            0.6 * lattice(u as i64, (v * 0.3) as i64, seed) * vnoise(u * 0.5, v * 0.5, seed + 3)
                + 0.25 * vnoise(u * 0.05, v * 0.05, seed + 4),
        ),
        Pattern::Checker => {
            let odd = (u.floor() as i64 + v.floor() as i64).rem_euclid(2) == 1;
            mix(t.base, t.accent, if odd { 0.95 } else { 0.05 } + 0.05 * vnoise(u * 8.0, v * 8.0, seed))
        }
        Pattern::Marble => {
            let g = ((u * 0.7 + 4.0 * fbm(u * 0.3, v * 0.3, seed)) * PI).sin().abs();
            mix(t.accent, t.base, g.powf(0.25))
        }
        Pattern::Weave => {
            let odd = (u.floor() as i64 + v.floor() as i64).rem_euclid(2) == 1;
            let f = if odd { u - u.floor() } else { v - v.floor() };
            mix(t.base, t.accent, 0.5 + 0.45 * (f * 2.0 * PI).sin() * 0.8 + 0.1 * vnoise(u, v, seed))
        }
        Pattern::Concrete => {
            // Mottled grey with dark pores.
            let pore = lattice((u * 9.0) as i64, (v * 9.0) as i64, seed + 5) > 0.97;
            mix(t.base, t.accent, if pore { 0.9 } else { 0.55 * fbm(u * 0.6, v * 0.6, seed) })
        }
        Pattern::Steel => {
            // Brushed: fine streaks along u, a broad sheen across.
            let streak = vnoise(u * 0.02, v * 12.0, seed);
            mix(t.base, t.accent, 0.6 * streak + 0.4 * (0.5 + 0.5 * (u * 0.15).sin()))
        }
        Pattern::Plywood => {
            // Wide, pale grain with the joints between sheets.
            let g = ((v * 0.35 + 1.2 * fbm(u * 0.03, v * 0.2, seed)) * PI).sin();
            let joint = (u / 18.0 - (u / 18.0).floor()) < 0.012;
            mix(t.base, t.accent, if joint { 1.0 } else { 0.35 * (0.5 + 0.5 * g) })
        }
    }
}

impl Renderer {
    /// Precomputes every pixel's ray (the undistortion is iterative: once per camera).
    pub fn new(intrinsics: &Intrinsics, crit: &UndistortCriteria) -> Renderer {
        let (w, h) = (intrinsics.width, intrinsics.height);
        let mut rays = Vec::with_capacity((w * h) as usize);
        for v in 0..h {
            for u in 0..w {
                rays.push(match intrinsics.undistort(Vector2::new(u as f64, v as f64), crit) {
                    Ok(n) => [n.x, n.y],
                    Err(_) => [f64::NAN, f64::NAN],
                });
            }
        }
        Renderer { intrinsics: intrinsics.clone(), rays }
    }

    pub fn width(&self) -> u32 {
        self.intrinsics.width
    }

    pub fn height(&self) -> u32 {
        self.intrinsics.height
    }

    /// A base-frame point → pixel (distortion applied), `None` behind the camera.
    pub fn project(&self, view: &View, p: &V3) -> Option<Vector2<f64>> {
        self.intrinsics.project(&view.to_camera(p))
    }

    fn rect_of(&self, view: &View, c: &V3, r: f64) -> [f64; 4] {
        let full = [f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY];
        let mut rect = [f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY];
        for i in 0..8 {
            let corner = c + V3::new(
                if i & 1 == 0 { -r } else { r },
                if i & 2 == 0 { -r } else { r },
                if i & 4 == 0 { -r } else { r },
            );
            let pc = view.to_camera(&corner);
            // Near or behind the lens (or far off-axis, where the radial model folds back):
            // no useful bound.
            if pc.z < 0.01 || (pc.x / pc.z).abs() > 2.0 || (pc.y / pc.z).abs() > 2.0 {
                return full;
            }
            let Some(px) = self.intrinsics.project(&pc) else { return full };
            rect = [rect[0].min(px.x), rect[1].max(px.x), rect[2].min(px.y), rect[3].max(px.y)];
        }
        [rect[0] - 3.0, rect[1] + 3.0, rect[2] - 3.0, rect[3] + 3.0]
    }

    /// Renders the scene seen from `view`. Only pixels inside `region` (x, y, w, h) are
    /// drawn (the rest stay black); `None` draws the whole frame.
    pub fn render(&self, scene: &Scene, view: &View, region: Option<(u32, u32, u32, u32)>) -> RenderOutput {
        self.render_with(scene, &[], view, region)
    }

    /// [`Renderer::render`] with `occluders` (the gripper: [`super::world::GripperModel::solids`])
    /// drawn in the gripper's dark grey: they hide objects (but cast no shadow), and their pixels
    /// belong to no object (id 0), so an object's visible box and fraction shrink behind them.
    pub fn render_with(
        &self,
        scene: &Scene,
        occluders: &[Solid],
        view: &View,
        region: Option<(u32, u32, u32, u32)>,
    ) -> RenderOutput {
        let (w, h) = (self.width(), self.height());
        let (rx, ry, rw, rh) = region.unwrap_or((0, 0, w, h));
        let (rx1, ry1) = ((rx + rw).min(w), (ry + rh).min(h));
        let rot: Matrix3<f64> = view.base_t_camera.rotation().into_inner();
        let o = view.base_t_camera.translation();
        let n_obj = scene.objects.len();
        let mut cands = Vec::new();
        for (k, obj) in scene.objects.iter().enumerate() {
            for (solid, paint) in obj.solids(scene.table_z_m) {
                let bound = solid.bounds();
                cands.push(Candidate { object: k, rect: self.rect_of(view, &bound.0, bound.1), solid, paint, bound });
            }
        }
        for solid in occluders {
            let bound = solid.bounds();
            let rect = self.rect_of(view, &bound.0, bound.1);
            cands.push(Candidate {
                object: OCCLUDER,
                rect,
                solid: solid.clone(),
                paint: Paint::Fixed(GRIPPER_RGB),
                bound,
            });
        }
        let l = &scene.light;
        let sh = &scene.shading;
        let tint = V3::from(sh.tint);
        // graspd's own style computes exactly what it always did (its frames are the shipped
        // models' training data): the same integer power and no tone curve.
        let graspd_look = *sh == super::scene::Shading::default();
        let (el, az) = (l.elevation_deg.to_radians(), l.azimuth_deg.to_radians());
        let light = V3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
        let mut rgb = RgbImage::new(w, h);
        let mut ids = vec![0u8; (w * h) as usize];
        let mut visible_px = vec![0u32; n_obj];
        let mut silhouette_px = vec![0u32; n_obj];
        let mut seen_here = vec![false; n_obj];
        let mut row: Vec<&Candidate> = Vec::new();
        let (cxp, cyp) = (self.intrinsics.cx, self.intrinsics.cy);
        let diag2 = (w as f64 / 2.0).powi(2) + (h as f64 / 2.0).powi(2);

        for v in ry..ry1 {
            let vf = v as f64;
            row.clear();
            row.extend(cands.iter().filter(|c| c.rect[2] <= vf && vf <= c.rect[3]));
            for u in rx..rx1 {
                let idx = (v * w + u) as usize;
                let [nx, ny] = self.rays[idx];
                if nx.is_nan() {
                    continue;
                }
                let d = rot * V3::new(nx, ny, 1.0);
                let t_table = if d.z < 0.0 { (scene.table_z_m - o.z) / d.z } else { f64::INFINITY };
                let uf = u as f64;
                let mut best: Option<(f64, &Candidate, super::solids::Hit)> = None;
                seen_here.iter_mut().for_each(|s| *s = false);
                for c in row.iter().filter(|c| c.rect[0] <= uf && uf <= c.rect[1]) {
                    if let Some(hit) = c.solid.hit(&o, &d, f64::INFINITY) {
                        // Below the table plane is hidden by the table.
                        if o.z + d.z * hit.t < scene.table_z_m - 1e-6 {
                            continue;
                        }
                        if c.object != OCCLUDER && !seen_here[c.object] {
                            seen_here[c.object] = true;
                            silhouette_px[c.object] += 1;
                        }
                        if hit.t < t_table && best.as_ref().is_none_or(|b| hit.t < b.0) {
                            best = Some((hit.t, c, hit));
                        }
                    }
                }
                let dn = d.normalize();
                let (albedo, normal, p, spec, occl) = match &best {
                    Some((t, c, hit)) => {
                        let base = if c.object == OCCLUDER {
                            GRIPPER_RGB
                        } else {
                            visible_px[c.object] += 1;
                            ids[idx] = c.object as u8 + 1;
                            scene.objects[c.object].albedo()
                        };
                        let (alb, spec) = match c.paint {
                            Paint::Albedo(f) => (V3::new(base[0] as f64, base[1] as f64, base[2] as f64) * f, 0.12),
                            Paint::Fixed(rgb) => (V3::new(rgb[0] as f64, rgb[1] as f64, rgb[2] as f64), 0.45),
                        };
                        (alb, hit.normal, o + d * *t, spec, if hit.inside { 0.6 } else { 1.0 })
                    }
                    None if t_table.is_finite() && t_table * d.norm() < 6.0 => {
                        let p = o + d * t_table;
                        (table_albedo(&scene.table, p.x, p.y), V3::z(), p, 0.04, 1.0)
                    }
                    None => {
                        // Nothing but the far wall.
                        let g = 90.0 + 40.0 * dn.z.max(0.0);
                        rgb.put_pixel(u, v, image::Rgb([g as u8, g as u8, (g + 8.0) as u8]));
                        continue;
                    }
                };
                let lit = if normal.dot(&light) > 0.0 {
                    self.unshadowed(&cands, &(p + normal * 2e-4), &light)
                } else {
                    false
                };
                let lambert = if lit { normal.dot(&light).max(0.0) * l.intensity } else { 0.0 };
                let half = (light - dn).normalize();
                let glint = if graspd_look {
                    normal.dot(&half).max(0.0).powi(24)
                } else {
                    normal.dot(&half).max(0.0).powf(sh.gloss)
                };
                let specular = if lit { spec * sh.specular * 255.0 * glint * l.intensity } else { 0.0 };
                let r2 = ((uf - cxp).powi(2) + (vf - cyp).powi(2)) / diag2;
                let vignette = 1.0 - 0.18 * r2;
                let diffuse = albedo * (l.ambient * occl + lambert * occl);
                let mut col = (diffuse.component_mul(&tint) + V3::repeat(specular)) * vignette;
                if !graspd_look {
                    col = col.map(|c| 255.0 * (c.max(0.0) / 255.0).powf(sh.gamma));
                }
                if scene.noise_seed != 0 {
                    let n = hash3(scene.noise_seed, u as u64, v as u64);
                    for (ch, cv) in col.iter_mut().enumerate() {
                        *cv += (((n >> (ch * 16)) & 0xff) as f64 / 255.0 - 0.5) * sh.noise;
                    }
                }
                rgb.put_pixel(u, v, image::Rgb(col.map(|c| c.round().clamp(0.0, 255.0) as u8).into()));
            }
        }
        RenderOutput { rgb, ids, visible_px, silhouette_px }
    }

    /// True when nothing blocks the light from `p`.
    fn unshadowed(&self, cands: &[Candidate], p: &V3, light: &V3) -> bool {
        // The gripper casts none: the rest of the arm is not drawn, and a floating gripper's
        // shadow would be no truer than none (and would change the frames a model was trained on).
        for c in cands.iter().filter(|c| c.object != OCCLUDER) {
            let (centre, r) = c.bound;
            let to = centre - p;
            let along = to.dot(light);
            if along < -r || (to - light * along).norm_squared() > r * r {
                continue;
            }
            if c.solid.hit(p, light, f64::INFINITY).is_some() {
                return false;
            }
        }
        true
    }
}
