//! Scene types, the scene file and the seeded generator with its splits.
//!
//! Objects stand on the table plane at a base-frame pose (x, y, yaw about z). Sizes are
//! `[length, width, height]` in metres in the object's own frame (x along its long axis).
//! Every graspable kind is at most 75 mm across its narrow side, so that the gripper can
//! open 10 mm wider within a Robotiq 2F-85's 85 mm stroke.

use std::f64::consts::PI;
use std::path::Path;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::solids::Solid;
use super::{Rng, SimError};

/// What an object is. The first eight are graspable and named in prompts; the rest are
/// distractor clutter, never named.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kind {
    Cup,
    Can,
    Bottle,
    Ball,
    Box,
    Banana,
    Bowl,
    Marker,
    // Distractors of the `seen` splits.
    Plate,
    Book,
    Pillar,
    // Distractors only in `unseen-clutter`.
    Egg,
    Cross,
    Dome,
}

pub const TARGET_KINDS: [Kind; 8] =
    [Kind::Cup, Kind::Can, Kind::Bottle, Kind::Ball, Kind::Box, Kind::Banana, Kind::Bowl, Kind::Marker];
pub const SEEN_DISTRACTORS: [Kind; 3] = [Kind::Plate, Kind::Book, Kind::Pillar];
pub const UNSEEN_DISTRACTORS: [Kind; 3] = [Kind::Egg, Kind::Cross, Kind::Dome];

impl Kind {
    pub fn name(self) -> &'static str {
        match self {
            Kind::Cup => "cup",
            Kind::Can => "can",
            Kind::Bottle => "bottle",
            Kind::Ball => "ball",
            Kind::Box => "box",
            Kind::Banana => "banana",
            Kind::Bowl => "bowl",
            Kind::Marker => "marker",
            Kind::Plate => "plate",
            Kind::Book => "book",
            Kind::Pillar => "pillar",
            Kind::Egg => "egg",
            Kind::Cross => "cross",
            Kind::Dome => "dome",
        }
    }

    /// A kind graspable by the 2F-85 and named in prompts.
    pub fn is_target(self) -> bool {
        TARGET_KINDS.contains(&self)
    }

    /// Round in plan view: grasps at several angles about the centre.
    pub fn is_round(self) -> bool {
        matches!(self, Kind::Cup | Kind::Can | Kind::Bottle | Kind::Ball | Kind::Bowl)
    }

    /// Size ranges `[length, width, height]` (min, max) in metres.
    fn size_ranges(self) -> [(f64, f64); 3] {
        match self {
            Kind::Cup => [(0.06, 0.075), (0.0, 0.0), (0.07, 0.10)],
            Kind::Can => [(0.055, 0.068), (0.0, 0.0), (0.09, 0.12)],
            Kind::Bottle => [(0.055, 0.075), (0.0, 0.0), (0.10, 0.13)],
            Kind::Ball => [(0.05, 0.075), (0.0, 0.0), (0.0, 0.0)],
            Kind::Box => [(0.06, 0.12), (0.04, 0.07), (0.04, 0.07)],
            Kind::Banana => [(0.13, 0.17), (0.03, 0.04), (0.0, 0.0)],
            Kind::Bowl => [(0.06, 0.075), (0.0, 0.0), (0.0, 0.0)],
            Kind::Marker => [(0.11, 0.14), (0.026, 0.03), (0.0, 0.0)],
            Kind::Plate => [(0.10, 0.14), (0.0, 0.0), (0.010, 0.016)],
            Kind::Book => [(0.12, 0.16), (0.08, 0.10), (0.015, 0.03)],
            Kind::Pillar => [(0.03, 0.04), (0.0, 0.0), (0.09, 0.12)],
            Kind::Egg => [(0.05, 0.07), (0.035, 0.045), (0.0, 0.0)],
            Kind::Cross => [(0.09, 0.12), (0.025, 0.035), (0.02, 0.04)],
            Kind::Dome => [(0.08, 0.11), (0.0, 0.0), (0.025, 0.04)],
        }
    }

    /// A random size: round kinds have width = length, and derived heights where the
    /// shape fixes them.
    pub fn random_size(self, rng: &mut Rng) -> [f64; 3] {
        let r = self.size_ranges();
        let l = rng.range(r[0].0, r[0].1);
        let w = if r[1].1 > 0.0 { rng.range(r[1].0, r[1].1) } else { l };
        let h = match self {
            Kind::Ball => l,
            Kind::Banana | Kind::Marker => w,
            Kind::Bowl => 0.45 * l,
            Kind::Egg => w * 0.9,
            _ => rng.range(r[2].0, r[2].1),
        };
        [l, w, h]
    }
}

/// A named colour and its nominal sRGB value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Colour {
    pub name: &'static str,
    pub rgb: [u8; 3],
}

const fn c(name: &'static str, r: u8, g: u8, b: u8) -> Colour {
    Colour { name, rgb: [r, g, b] }
}

/// Colours of graspable objects in every split but `unseen-colour`.
pub const SEEN_COLOURS: [Colour; 8] = [
    c("red", 200, 30, 35),
    c("green", 40, 150, 60),
    c("blue", 30, 70, 190),
    c("yellow", 230, 200, 40),
    c("orange", 240, 120, 20),
    c("purple", 120, 50, 150),
    c("white", 235, 235, 228),
    c("black", 32, 32, 34),
];
/// Only in `unseen-colour`.
pub const UNSEEN_COLOURS: [Colour; 4] =
    [c("pink", 245, 140, 185), c("cyan", 40, 200, 215), c("brown", 125, 78, 40), c("lime", 165, 225, 45)];
/// Distractors are neutral in every split, so a split varies only what it names.
pub const DISTRACTOR_COLOURS: [Colour; 4] =
    [c("grey", 122, 122, 120), c("beige", 205, 190, 155), c("slate", 78, 88, 100), c("tan", 172, 142, 102)];

pub fn colour_by_name(name: &str) -> Option<Colour> {
    SEEN_COLOURS.iter().chain(&UNSEEN_COLOURS).chain(&DISTRACTOR_COLOURS).find(|c| c.name == name).copied()
}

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
    fn banana_spine(&self) -> [(f64, f64); 4] {
        let [l, _, _] = self.size_m;
        let s = 0.25 * l; // sagitta of the bend
        let mut p = [(0.0, 0.0); 4];
        for (i, q) in p.iter_mut().enumerate() {
            let u = -0.5 + i as f64 / 3.0;
            *q = (u * l, s * (1.0 - 4.0 * u * u) - s / 2.0);
        }
        p
    }

    fn to_base(&self, lx: f64, ly: f64) -> (f64, f64) {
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

/// Table-top pattern.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Pattern {
    Wood,
    Laminate,
    Mat,
    Linen,
    // Only in `unseen-background`.
    Checker,
    Marble,
    Weave,
}

pub const SEEN_PATTERNS: [Pattern; 4] = [Pattern::Wood, Pattern::Laminate, Pattern::Mat, Pattern::Linen];
pub const UNSEEN_PATTERNS: [Pattern; 3] = [Pattern::Checker, Pattern::Marble, Pattern::Weave];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TableStyle {
    pub pattern: Pattern,
    pub base: [u8; 3],
    pub accent: [u8; 3],
    /// Feature size of the pattern, metres.
    pub scale_m: f64,
    /// Pattern orientation, degrees.
    #[serde(default)]
    pub angle_deg: f64,
}

impl Default for TableStyle {
    fn default() -> Self {
        TableStyle {
            pattern: Pattern::Wood,
            base: [186, 150, 110],
            accent: [150, 112, 76],
            scale_m: 0.02,
            angle_deg: 10.0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Light {
    pub azimuth_deg: f64,
    pub elevation_deg: f64,
    /// Direct light, 0..~1.2.
    pub intensity: f64,
    /// Ambient light, 0..1.
    pub ambient: f64,
}

impl Default for Light {
    fn default() -> Self {
        Light { azimuth_deg: 35.0, elevation_deg: 60.0, intensity: 0.85, ambient: 0.35 }
    }
}

/// A tabletop scene in the base frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    /// Table plane height in the base frame. Generated scenes (trials, datasets) take the
    /// cell's `[cell] table_z_m`; a scene file sets its own (default 0).
    #[serde(default)]
    pub table_z_m: f64,
    #[serde(default)]
    pub table: TableStyle,
    #[serde(default)]
    pub light: Light,
    /// Seeds the sensor noise (0: none).
    #[serde(default)]
    pub noise_seed: u64,
    #[serde(default)]
    pub objects: Vec<SceneObject>,
}

impl Scene {
    /// Reads a scene file (TOML, or JSON by extension) and checks it.
    pub fn load(path: &Path) -> Result<Scene, SimError> {
        let text = std::fs::read_to_string(path).map_err(|e| SimError::Io { path: path.to_owned(), source: e })?;
        let err = |m: String| SimError::SceneFile { path: path.to_owned(), message: m };
        let scene: Scene = if path.extension().is_some_and(|e| e == "json") {
            let de = &mut serde_json::Deserializer::from_str(&text);
            serde_path_to_error::deserialize(de).map_err(|e| err(format!("{}: {}", e.path(), e.inner())))?
        } else {
            toml::from_str(&text).map_err(|e| {
                let at = e
                    .span()
                    .map(|s| format!("line {}: ", text[..s.start].matches('\n').count() + 1))
                    .unwrap_or_default();
                err(format!("{at}{}", e.message()))
            })?
        };
        scene.validate().map_err(err)?;
        Ok(scene)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a scene serialises")
    }

    /// Checks sizes and names; the message names the object by index.
    pub fn validate(&self) -> Result<(), String> {
        for (i, o) in self.objects.iter().enumerate() {
            let at = format!("objects[{i}] ({})", o.kind.name());
            if o.size_m.iter().chain([o.x, o.y, o.yaw_deg].iter()).any(|v| !v.is_finite())
                || o.size_m.iter().any(|&v| v <= 0.0)
            {
                return Err(format!("{at}: x, y, yaw_deg must be finite and size_m positive, got {o:?}"));
            }
            if o.size_m.iter().any(|&v| v > 0.5) {
                return Err(format!("{at}: size_m {:?} is larger than 0.5 m: sizes are in metres", o.size_m));
            }
            if o.kind.is_target() && o.size_m[0].min(o.size_m[1]) > 0.085 {
                return Err(format!(
                    "{at}: {:.3} m across its narrow side does not fit a 2F-85 (85 mm)",
                    o.size_m[0].min(o.size_m[1])
                ));
            }
            if o.rgb.is_none() && colour_by_name(&o.colour).is_none() {
                return Err(format!("{at}: unknown colour {:?} (give rgb = [r, g, b] for a new one)", o.colour));
            }
            for (j, p) in self.objects.iter().enumerate().take(i) {
                if o.lift_m == 0.0 && p.lift_m == 0.0 && footprints_overlap(p, o, 0.0) {
                    return Err(format!("{at} and objects[{j}] ({}) overlap on the table", p.kind.name()));
                }
            }
        }
        Ok(())
    }

    /// Index of the object a prompt names, if exactly one matches ("red cup", or "cup"
    /// when only one cup is on the table).
    pub fn find(&self, name: &str) -> Option<usize> {
        let name = name.trim().to_lowercase();
        let hits: Vec<usize> = (0..self.objects.len())
            .filter(|&i| {
                let o = &self.objects[i];
                o.kind.is_target() && (o.full_name() == name || o.kind.name() == name)
            })
            .collect();
        match hits.as_slice() {
            [i] => Some(*i),
            _ => hits.iter().copied().find(|&i| self.objects[i].full_name() == name),
        }
    }

    /// The name a prompt uses for object `i`: "colour kind" when its kind is ambiguous
    /// here, otherwise "kind" or "colour kind" as `prefer_full` says.
    pub fn prompt_name(&self, i: usize, prefer_full: bool) -> String {
        let o = &self.objects[i];
        let same_kind = self.objects.iter().filter(|p| p.kind == o.kind).count();
        if same_kind > 1 || prefer_full {
            o.full_name()
        } else {
            o.kind.name().to_string()
        }
    }
}

/// The dataset splits (object kinds are the same in all of them).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Split {
    Seen,
    UnseenColour,
    UnseenBackground,
    UnseenClutter,
}

impl Split {
    pub const ALL: [Split; 4] = [Split::Seen, Split::UnseenColour, Split::UnseenBackground, Split::UnseenClutter];

    pub fn name(self) -> &'static str {
        match self {
            Split::Seen => "seen",
            Split::UnseenColour => "unseen-colour",
            Split::UnseenBackground => "unseen-background",
            Split::UnseenClutter => "unseen-clutter",
        }
    }

    pub fn parse(s: &str) -> Result<Split, SimError> {
        Split::ALL.into_iter().find(|p| p.name() == s || p.name().replace('-', "_") == s).ok_or_else(|| {
            SimError::BadArgument(format!(
                "split {s:?}: expected one of seen, unseen-colour, unseen-background, unseen-clutter"
            ))
        })
    }

    fn colours(self) -> &'static [Colour] {
        if self == Split::UnseenColour {
            &UNSEEN_COLOURS
        } else {
            &SEEN_COLOURS
        }
    }

    fn patterns(self) -> &'static [Pattern] {
        if self == Split::UnseenBackground {
            &UNSEEN_PATTERNS
        } else {
            &SEEN_PATTERNS
        }
    }

    fn distractors(self) -> &'static [Kind] {
        if self == Split::UnseenClutter {
            &UNSEEN_DISTRACTORS
        } else {
            &SEEN_DISTRACTORS
        }
    }
}

fn jitter_rgb(rng: &mut Rng, rgb: [u8; 3], amount: f64) -> [u8; 3] {
    let k = 1.0 + rng.range(-amount, amount);
    rgb.map(|v| (v as f64 * k + rng.range(-6.0, 6.0)).round().clamp(0.0, 255.0) as u8)
}

/// A random table style of the split.
pub fn random_table(rng: &mut Rng, split: Split) -> TableStyle {
    let pattern = *rng.pick(split.patterns());
    let (base, accent, scale): ([u8; 3], [u8; 3], (f64, f64)) = match pattern {
        Pattern::Wood => ([186, 150, 110], [140, 102, 68], (0.01, 0.03)),
        Pattern::Laminate => ([150, 152, 150], [120, 122, 124], (0.004, 0.01)),
        Pattern::Mat => ([58, 110, 80], [200, 210, 200], (0.03, 0.05)),
        Pattern::Linen => ([222, 216, 200], [196, 188, 170], (0.003, 0.008)),
        Pattern::Checker => ([70, 70, 120], [190, 190, 205], (0.02, 0.05)),
        Pattern::Marble => ([228, 228, 226], [120, 124, 130], (0.02, 0.06)),
        Pattern::Weave => ([60, 84, 130], [110, 132, 170], (0.003, 0.007)),
    };
    TableStyle {
        pattern,
        base: jitter_rgb(rng, base, 0.12),
        accent: jitter_rgb(rng, accent, 0.12),
        scale_m: rng.range(scale.0, scale.1),
        angle_deg: rng.range(0.0, 180.0),
    }
}

/// Where objects may go: a base-frame rectangle to sample from, and a test that the
/// object (fully, for targets) lands inside the camera's working image and the arm's
/// workspace.
pub struct Placement<'a> {
    pub x: (f64, f64),
    pub y: (f64, f64),
    pub fits: &'a dyn Fn(&SceneObject) -> bool,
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

/// A random scene of the split: 1–5 objects, at least one graspable, distractors
/// sometimes among them; same-kind objects differ in colour, and in `unseen-colour`
/// every kind is unique (its prompt names the kind only).
pub fn generate(rng: &mut Rng, split: Split, table_z_m: f64, place: &Placement) -> Scene {
    let mut n_total = [1usize, 2, 2, 3, 3, 3, 4, 4, 4, 5, 5][rng.below(11)];
    if split == Split::UnseenClutter {
        n_total = n_total.max(2);
    }
    let table = random_table(rng, split);
    let light = Light {
        azimuth_deg: rng.range(0.0, 360.0),
        elevation_deg: rng.range(35.0, 85.0),
        intensity: rng.range(0.6, 1.05),
        ambient: rng.range(0.22, 0.45),
    };
    let mut objects: Vec<SceneObject> = Vec::new();
    for i in 0..n_total {
        let distractor = match split {
            // Clutter is what this split is about: at least one unseen distractor.
            Split::UnseenClutter => i == 1 || (i > 1 && rng.chance(0.35)),
            _ => i > 0 && rng.chance(0.35),
        };
        let (kind, colour) = if distractor {
            (*rng.pick(split.distractors()), *rng.pick(&DISTRACTOR_COLOURS))
        } else {
            let mut pick = None;
            for _ in 0..20 {
                let k = *rng.pick(&TARGET_KINDS);
                let c = *rng.pick(split.colours());
                let clash = objects.iter().any(|o| o.kind == k && (split == Split::UnseenColour || o.colour == c.name));
                if !clash {
                    pick = Some((k, c));
                    break;
                }
            }
            let Some(p) = pick else { continue };
            p
        };
        let size_m = kind.random_size(rng);
        let yaw_deg = rng.range(-180.0, 180.0);
        let rgb = Some(jitter_rgb(rng, colour.rgb, 0.08));
        for _ in 0..60 {
            let o = SceneObject {
                kind,
                colour: colour.name.to_string(),
                rgb,
                x: rng.range(place.x.0, place.x.1),
                y: rng.range(place.y.0, place.y.1),
                yaw_deg,
                size_m,
                lift_m: 0.0,
            };
            if objects.iter().any(|p| footprints_overlap(p, &o, 0.006)) || !(place.fits)(&o) {
                continue;
            }
            objects.push(o);
            break;
        }
    }
    Scene { table_z_m, table, light, noise_seed: rng.next_u64() | 1, objects }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn anywhere() -> impl Fn(&SceneObject) -> bool {
        |o: &SceneObject| o.x.abs() < 1.0
    }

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

    #[test]
    fn splits_keep_their_vocabulary() {
        let fits = anywhere();
        let place = Placement { x: (0.3, 0.6), y: (-0.15, 0.15), fits: &fits };
        for split in Split::ALL {
            for i in 0..40 {
                let s = generate(&mut Rng::derive(1, split.name(), i), split, 0.0, &place);
                assert!(s.objects.iter().any(|o| o.kind.is_target()), "{split:?} {i}");
                for o in &s.objects {
                    if o.kind.is_target() {
                        let unseen = UNSEEN_COLOURS.iter().any(|c| c.name == o.colour);
                        assert_eq!(unseen, split == Split::UnseenColour, "{split:?} {o:?}");
                    } else {
                        assert_eq!(UNSEEN_DISTRACTORS.contains(&o.kind), split == Split::UnseenClutter);
                    }
                }
                assert_eq!(UNSEEN_PATTERNS.contains(&s.table.pattern), split == Split::UnseenBackground);
                if split == Split::UnseenColour {
                    let kinds: Vec<Kind> = s.objects.iter().filter(|o| o.kind.is_target()).map(|o| o.kind).collect();
                    assert!(kinds.iter().all(|k| kinds.iter().filter(|j| *j == k).count() == 1));
                }
                if split == Split::UnseenClutter && s.objects.len() > 1 {
                    assert!(s.objects.iter().any(|o| !o.kind.is_target()));
                }
            }
        }
    }

    #[test]
    fn prompt_names_disambiguate_and_find_resolves() {
        let o = |k, c: &str, x| SceneObject {
            kind: k,
            colour: c.into(),
            rgb: None,
            x,
            y: 0.0,
            yaw_deg: 0.0,
            size_m: [0.07, 0.07, 0.09],
            lift_m: 0.0,
        };
        let s = Scene {
            table_z_m: 0.0,
            table: TableStyle::default(),
            light: Light::default(),
            noise_seed: 0,
            objects: vec![o(Kind::Cup, "red", 0.3), o(Kind::Cup, "blue", 0.4), o(Kind::Ball, "green", 0.5)],
        };
        assert_eq!(s.prompt_name(0, false), "red cup");
        assert_eq!(s.prompt_name(2, false), "ball");
        assert_eq!(s.prompt_name(2, true), "green ball");
        assert_eq!(s.find("blue cup"), Some(1));
        assert_eq!(s.find("cup"), None, "ambiguous");
        assert_eq!(s.find("ball"), Some(2));
        let back: Scene = toml::from_str(&s.to_toml()).unwrap();
        assert_eq!(back, s);
    }
}
