//! The seeded scene generator and its splits (seen, unseen colour, unseen background,
//! unseen clutter): random tables, lights, objects and their placement.

use serde::{Deserialize, Serialize};

use super::colours::{colour_by_name, Colour, DISTRACTOR_COLOURS, SEEN_COLOURS, UNSEEN_COLOURS};
use super::kinds::{Kind, SEEN_DISTRACTORS, TARGET_KINDS, UNSEEN_DISTRACTORS};
use super::object::{footprints_overlap, SceneObject};
use super::style::{CellStyle, Light, Pattern, Shading, TableStyle, SEEN_PATTERNS, UNSEEN_PATTERNS, WORKSHOP_PATTERNS};
use super::Scene;
use crate::sim::{Rng, SimError};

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

    /// The graspable objects' colours of this split.
    pub fn colours(self) -> &'static [Colour] {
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

/// A random table style of the split (graspd's style).
pub fn random_table(rng: &mut Rng, split: Split) -> TableStyle {
    random_table_of(rng, split.patterns())
}

fn random_table_of(rng: &mut Rng, patterns: &[Pattern]) -> TableStyle {
    let pattern = *rng.pick(patterns);
    let (base, accent, scale): ([u8; 3], [u8; 3], (f64, f64)) = match pattern {
        Pattern::Wood => ([186, 150, 110], [140, 102, 68], (0.01, 0.03)),
        Pattern::Laminate => ([150, 152, 150], [120, 122, 124], (0.004, 0.01)),
        Pattern::Mat => ([58, 110, 80], [200, 210, 200], (0.03, 0.05)),
        Pattern::Linen => ([222, 216, 200], [196, 188, 170], (0.003, 0.008)),
        Pattern::Checker => ([70, 70, 120], [190, 190, 205], (0.02, 0.05)),
        Pattern::Marble => ([228, 228, 226], [120, 124, 130], (0.02, 0.06)),
        Pattern::Weave => ([60, 84, 130], [110, 132, 170], (0.003, 0.007)),
        Pattern::Concrete => ([150, 148, 142], [96, 94, 90], (0.01, 0.03)),
        Pattern::Steel => ([176, 180, 184], [130, 134, 140], (0.002, 0.005)),
        Pattern::Plywood => ([214, 186, 140], [176, 140, 96], (0.01, 0.02)),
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

/// A random scene of the split: 1–5 objects, at least one graspable, distractors
/// sometimes among them; same-kind objects differ in colour, and in `unseen-colour`
/// every kind is unique (its prompt names the kind only).
///
/// `confusable` leans a training stream on the neighbours that wrong-object groundings go
/// to: with that probability each later graspable object takes the colour (another kind)
/// or the kind (another colour) of an earlier one, and stands within 12 cm of it. At 0 the
/// scene is drawn exactly as before, draw for draw (evaluation sets and trials use 0).
///
/// `style`: graspd's draws exactly what it always drew; `workshop` draws its own table tops
/// (whatever the split), a lower, tinted light, its shading and its object proportions
/// ([`Kind::random_size_in`]). Kinds, colours and placement follow the split in both.
pub fn generate(
    rng: &mut Rng,
    split: Split,
    style: CellStyle,
    table_z_m: f64,
    place: &Placement,
    confusable: f64,
) -> Scene {
    let mut n_total = [1usize, 2, 2, 3, 3, 3, 4, 4, 4, 5, 5][rng.below(11)];
    if split == Split::UnseenClutter {
        n_total = n_total.max(2);
    }
    let (table, light, shading) = match style {
        CellStyle::Graspd => {
            let table = random_table(rng, split);
            let light = Light {
                azimuth_deg: rng.range(0.0, 360.0),
                elevation_deg: rng.range(35.0, 85.0),
                intensity: rng.range(0.6, 1.05),
                ambient: rng.range(0.22, 0.45),
            };
            (table, light, Shading::default())
        }
        CellStyle::Workshop => {
            let table = random_table_of(rng, &WORKSHOP_PATTERNS);
            // Lamps at the side rather than overhead: long shadows, stronger direct light.
            let light = Light {
                azimuth_deg: rng.range(0.0, 360.0),
                elevation_deg: rng.range(25.0, 55.0),
                intensity: rng.range(0.85, 1.25),
                ambient: rng.range(0.15, 0.3),
            };
            // Warm tungsten or cool fluorescent light, and a camera that lifts the shadows.
            let warm = rng.chance(0.5);
            let k = rng.range(0.06, 0.14);
            let tint = if warm { [1.0 + k, 1.0, 1.0 - 1.5 * k] } else { [1.0 - k, 1.0, 1.0 + k] };
            let shading = Shading {
                tint,
                gloss: rng.range(40.0, 90.0),
                specular: rng.range(1.8, 3.0),
                gamma: rng.range(0.72, 0.9),
                noise: rng.range(9.0, 14.0),
            };
            (table, light, shading)
        }
    };
    let mut objects: Vec<SceneObject> = Vec::new();
    for i in 0..n_total {
        let distractor = match split {
            // Clutter is what this split is about: at least one unseen distractor.
            Split::UnseenClutter => i == 1 || (i > 1 && rng.chance(0.35)),
            _ => i > 0 && rng.chance(0.35),
        };
        // An earlier graspable object this one is to be confused with (never when confusable is 0).
        let partner = if !distractor && confusable > 0.0 && rng.chance(confusable) {
            let earlier: Vec<&SceneObject> = objects.iter().filter(|o| o.kind.is_target()).collect();
            (!earlier.is_empty()).then(|| earlier[rng.below(earlier.len())].clone())
        } else {
            None
        };
        let (kind, colour) = if distractor {
            (*rng.pick(split.distractors()), *rng.pick(&DISTRACTOR_COLOURS))
        } else {
            let mut pick = None;
            for _ in 0..20 {
                let mut k = *rng.pick(&TARGET_KINDS);
                let mut c = *rng.pick(split.colours());
                if let Some(p) = &partner {
                    // unseen-colour keeps every kind unique, so there the partner lends its colour.
                    if split == Split::UnseenColour || rng.chance(0.5) {
                        c = colour_by_name(&p.colour).unwrap_or(c);
                    } else {
                        k = p.kind;
                    }
                }
                let clash = objects.iter().any(|o| o.kind == k && (split == Split::UnseenColour || o.colour == c.name));
                if !clash {
                    pick = Some((k, c));
                    break;
                }
            }
            let Some(p) = pick else { continue };
            p
        };
        let size_m = kind.random_size_in(style, rng);
        let yaw_deg = rng.range(-180.0, 180.0);
        let rgb = Some(jitter_rgb(rng, colour.rgb, 0.08));
        for attempt in 0..60 {
            let (x, y) = match &partner {
                // Near the partner first (where an oblique view overlaps them), anywhere after.
                Some(p) if attempt < 30 => (
                    (p.x + rng.range(-0.12, 0.12)).clamp(place.x.0, place.x.1),
                    (p.y + rng.range(-0.12, 0.12)).clamp(place.y.0, place.y.1),
                ),
                _ => (rng.range(place.x.0, place.x.1), rng.range(place.y.0, place.y.1)),
            };
            let o = SceneObject { kind, colour: colour.name.to_string(), rgb, x, y, yaw_deg, size_m, lift_m: 0.0 };
            if objects.iter().any(|p| footprints_overlap(p, &o, 0.006)) || !(place.fits)(&o) {
                continue;
            }
            objects.push(o);
            break;
        }
    }
    Scene { table_z_m, table, light, shading, noise_seed: rng.next_u64() | 1, objects }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn anywhere() -> impl Fn(&SceneObject) -> bool {
        |o: &SceneObject| o.x.abs() < 1.0
    }

    #[test]
    fn splits_keep_their_vocabulary() {
        let fits = anywhere();
        let place = Placement { x: (0.3, 0.6), y: (-0.15, 0.15), fits: &fits };
        for split in Split::ALL {
            for i in 0..40 {
                let s = generate(&mut Rng::derive(1, split.name(), i), split, CellStyle::Graspd, 0.0, &place, 0.0);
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
    fn the_workshop_style_draws_its_own_tables_light_and_proportions() {
        let fits = anywhere();
        let place = Placement { x: (0.3, 0.6), y: (-0.15, 0.15), fits: &fits };
        let (mut warm, mut n, mut squat_cups, mut cups) = (0, 0, 0, 0);
        for split in Split::ALL {
            for i in 0..40 {
                let g = generate(&mut Rng::derive(1, split.name(), i), split, CellStyle::Graspd, 0.0, &place, 0.0);
                let w = generate(&mut Rng::derive(1, split.name(), i), split, CellStyle::Workshop, 0.0, &place, 0.0);
                assert_eq!(g.shading, Shading::default(), "graspd's style keeps its look");
                assert!(!WORKSHOP_PATTERNS.contains(&g.table.pattern));
                assert!(WORKSHOP_PATTERNS.contains(&w.table.pattern), "{split:?} {i}: {:?}", w.table.pattern);
                assert!(w.shading.gamma < 1.0 && w.shading.gloss > 24.0 && w.shading.noise > 6.0);
                assert!((25.0..=55.0).contains(&w.light.elevation_deg));
                warm += (w.shading.tint[0] > w.shading.tint[2]) as usize;
                n += 1;
                for o in w.objects.iter().filter(|o| o.kind.is_target()) {
                    // Still graspable: at most 75 mm across the narrow side.
                    assert!(o.size_m[1].min(o.size_m[0]) <= 0.075 + 1e-9, "{o:?}");
                    if o.kind == Kind::Cup {
                        cups += 1;
                        squat_cups += (o.size_m[2] < o.size_m[0]) as usize;
                    }
                }
                // Kinds and colours still follow the split.
                for o in w.objects.iter().filter(|o| o.kind.is_target()) {
                    let unseen = UNSEEN_COLOURS.iter().any(|c| c.name == o.colour);
                    assert_eq!(unseen, split == Split::UnseenColour, "{split:?} {o:?}");
                }
            }
        }
        assert!(warm > n / 4 && warm < 3 * n / 4, "{warm} of {n} warm");
        assert!(cups > 10 && squat_cups * 2 > cups, "{squat_cups} of {cups} cups squat");
    }

    #[test]
    fn confusable_neighbours_share_a_colour_or_a_kind_and_stand_near() {
        let fits = anywhere();
        let place = Placement { x: (0.3, 0.6), y: (-0.15, 0.15), fits: &fits };
        let (mut later, mut near, mut plain_shared, mut plain_later) = (0, 0, 0, 0);
        for i in 0..200 {
            for (confusable, seed) in [(1.0, 7), (0.0, 8)] {
                let s = generate(
                    &mut Rng::derive(seed, "seen", i),
                    Split::Seen,
                    CellStyle::Graspd,
                    0.0,
                    &place,
                    confusable,
                );
                let targets: Vec<&SceneObject> = s.objects.iter().filter(|o| o.kind.is_target()).collect();
                for (j, o) in targets.iter().enumerate().skip(1) {
                    let partners: Vec<&&SceneObject> =
                        targets[..j].iter().filter(|p| p.kind == o.kind || p.colour == o.colour).collect();
                    if confusable == 0.0 {
                        plain_later += 1;
                        plain_shared += !partners.is_empty() as usize;
                        continue;
                    }
                    later += 1;
                    assert!(!partners.is_empty(), "scene {i}: {o:?} shares nothing with {:?}", &targets[..j]);
                    near += partners.iter().any(|p| (p.x - o.x).abs() <= 0.12 && (p.y - o.y).abs() <= 0.12) as usize;
                }
            }
        }
        assert!(later > 100, "{later} later targets");
        assert!(near * 10 >= later * 9, "{near} of {later} near a partner");
        // The plain stream shares a colour or kind by chance only (1 - (7/8)^2 per pair, ~0.23).
        assert!((plain_shared as f64) < 0.45 * plain_later as f64, "{plain_shared} of {plain_later}");
    }
}
