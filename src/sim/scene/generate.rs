//! The seeded scene generator and its splits (seen, unseen colour, unseen background,
//! unseen clutter): random tables, lights, objects and their placement.

use serde::{Deserialize, Serialize};

use super::colours::{colour_by_name, Colour, DISTRACTOR_COLOURS, SEEN_COLOURS, UNSEEN_COLOURS};
use super::kinds::{Kind, SEEN_DISTRACTORS, TARGET_KINDS, UNSEEN_DISTRACTORS};
use super::object::{footprints_overlap, SceneObject};
use super::style::{Light, Pattern, TableStyle, SEEN_PATTERNS, UNSEEN_PATTERNS};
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

/// A random scene of the split: 1–5 objects, at least one graspable, distractors
/// sometimes among them; same-kind objects differ in colour, and in `unseen-colour`
/// every kind is unique (its prompt names the kind only).
///
/// `confusable` leans a training stream on the neighbours that wrong-object groundings go
/// to: with that probability each later graspable object takes the colour (another kind)
/// or the kind (another colour) of an earlier one, and stands within 12 cm of it. At 0 the
/// scene is drawn exactly as before, draw for draw (evaluation sets and trials use 0).
pub fn generate(rng: &mut Rng, split: Split, table_z_m: f64, place: &Placement, confusable: f64) -> Scene {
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
        let size_m = kind.random_size(rng);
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
    Scene { table_z_m, table, light, noise_seed: rng.next_u64() | 1, objects }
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
                let s = generate(&mut Rng::derive(1, split.name(), i), split, 0.0, &place, 0.0);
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
    fn confusable_neighbours_share_a_colour_or_a_kind_and_stand_near() {
        let fits = anywhere();
        let place = Placement { x: (0.3, 0.6), y: (-0.15, 0.15), fits: &fits };
        let (mut later, mut near, mut plain_shared, mut plain_later) = (0, 0, 0, 0);
        for i in 0..200 {
            for (confusable, seed) in [(1.0, 7), (0.0, 8)] {
                let s = generate(&mut Rng::derive(seed, "seen", i), Split::Seen, 0.0, &place, confusable);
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
