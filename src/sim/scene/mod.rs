//! Scene types, the scene file and the seeded generator with its splits.
//!
//! Objects stand on the table plane at a base-frame pose (x, y, yaw about z). Sizes are
//! `[length, width, height]` in metres in the object's own frame (x along its long axis).
//! Every graspable kind is at most 75 mm across its narrow side, so that the gripper can
//! open 10 mm wider within a Robotiq 2F-85's 85 mm stroke.
//!
//! - `kinds`: what an object is ([`Kind`]), the kind lists and size ranges;
//! - `colours`: the named colours ([`Colour`]) of each split;
//! - `object`: one object on the table ([`SceneObject`]), its footprint and solids;
//! - `grasps`: how an object is taken ([`GraspSpec`]);
//! - `style`: the table-top pattern ([`TableStyle`]), the [`Light`], the [`Shading`] and the
//!   cell's [`CellStyle`];
//! - `file`: the scene file (load, write, validate);
//! - `generate`: the seeded generator and its splits ([`Split`], [`generate`]).
//!
//! This file: the [`Scene`] and how a prompt names its objects (or one it does not hold).

mod colours;
mod file;
mod generate;
mod grasps;
mod kinds;
mod object;
mod style;

use serde::{Deserialize, Serialize};

use crate::sim::Rng;

pub use colours::{colour_by_name, Colour, DISTRACTOR_COLOURS, SEEN_COLOURS, UNSEEN_COLOURS};
pub use generate::{generate, random_table, Placement, Split};
pub use grasps::GraspSpec;
pub use kinds::{Kind, SEEN_DISTRACTORS, TARGET_KINDS, UNSEEN_DISTRACTORS};
pub use object::{footprints_overlap, Paint, SceneObject};
pub use style::{CellStyle, Light, Pattern, Shading, TableStyle, SEEN_PATTERNS, UNSEEN_PATTERNS, WORKSHOP_PATTERNS};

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
    #[serde(default)]
    pub shading: Shading,
    /// Seeds the sensor noise (0: none).
    #[serde(default)]
    pub noise_seed: u64,
    #[serde(default)]
    pub objects: Vec<SceneObject>,
}

impl Scene {
    /// A table at `table_z_m` in graspd's style (the default table, light and shading), no
    /// noise, no objects: the start of a hand-made scene.
    pub fn empty(table_z_m: f64) -> Scene {
        Scene {
            table_z_m,
            table: TableStyle::default(),
            light: Light::default(),
            shading: Shading::default(),
            noise_seed: 0,
            objects: Vec::new(),
        }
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

impl Scene {
    /// A name that no object of the scene answers to (`find` gives None): a graspable kind
    /// absent from it, or (unless `kinds_only`, as in `unseen-colour`, whose prompts name
    /// kinds) a present kind in one of `colours` that no object of that kind has. The
    /// operator's "grasp the ball" with no ball on the table, which must be refused.
    pub fn absent_name(&self, colours: &[Colour], kinds_only: bool, rng: &mut Rng) -> String {
        let present: Vec<Kind> = self.objects.iter().filter(|o| o.kind.is_target()).map(|o| o.kind).collect();
        let missing: Vec<Kind> = TARGET_KINDS.iter().copied().filter(|k| !present.contains(k)).collect();
        if kinds_only || present.is_empty() || rng.chance(0.5) {
            // At most 5 objects of 8 kinds: a kind is always missing.
            let k = *rng.pick(&missing);
            return if kinds_only || rng.chance(0.5) {
                k.name().to_string()
            } else {
                format!("{} {}", rng.pick(colours).name, k.name())
            };
        }
        let k = *rng.pick(&present);
        let free: Vec<&Colour> =
            colours.iter().filter(|c| !self.objects.iter().any(|o| o.kind == k && o.colour == c.name)).collect();
        format!("{} {}", rng.pick(&free).name, k.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
            objects: vec![o(Kind::Cup, "red", 0.3), o(Kind::Cup, "blue", 0.4), o(Kind::Ball, "green", 0.5)],
            ..Scene::empty(0.0)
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

    #[test]
    fn absent_names_name_nothing_in_the_scene() {
        let fits = |o: &SceneObject| o.x.abs() < 1.0;
        let place = Placement { x: (0.3, 0.6), y: (-0.15, 0.15), fits: &fits };
        let (mut kinds, mut colours) = (0, 0);
        for split in Split::ALL {
            for i in 0..100 {
                let mut rng = Rng::derive(3, split.name(), i);
                let s = generate(&mut rng, split, CellStyle::Graspd, 0.0, &place, 0.0);
                let only = split == Split::UnseenColour;
                let name = s.absent_name(split.colours(), only, &mut rng);
                assert_eq!(s.find(&name), None, "{name:?} in {:?}", s.objects);
                let kind = name.rsplit(' ').next().unwrap();
                let kind_present = s.objects.iter().any(|o| o.kind.name() == kind);
                kinds += !kind_present as usize;
                colours += kind_present as usize;
                if only {
                    assert!(!name.contains(' ') && !kind_present, "{name:?}");
                }
            }
        }
        // Both kinds of absent name are drawn: a missing kind, and a present kind in another colour.
        assert!(kinds > 100 && colours > 50, "{kinds} missing kinds, {colours} other colours");
    }
}
