//! What an object is: the kinds (graspable targets and distractor clutter), the lists
//! the splits draw from, and each kind's size ranges.

use serde::{Deserialize, Serialize};

use super::style::CellStyle;
use crate::sim::Rng;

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

    /// The workshop style's proportions: squat mugs, tall cans and slim bottles, small balls,
    /// flat boxes, short bananas, wide bowls, thick markers (narrow sides still at most 75 mm).
    fn workshop_size_ranges(self) -> [(f64, f64); 3] {
        match self {
            Kind::Cup => [(0.068, 0.075), (0.0, 0.0), (0.055, 0.07)],
            Kind::Can => [(0.05, 0.058), (0.0, 0.0), (0.11, 0.13)],
            Kind::Bottle => [(0.045, 0.058), (0.0, 0.0), (0.12, 0.15)],
            Kind::Ball => [(0.04, 0.055), (0.0, 0.0), (0.0, 0.0)],
            Kind::Box => [(0.09, 0.15), (0.05, 0.075), (0.025, 0.04)],
            Kind::Banana => [(0.11, 0.13), (0.032, 0.042), (0.0, 0.0)],
            Kind::Bowl => [(0.07, 0.075), (0.0, 0.0), (0.0, 0.0)],
            Kind::Marker => [(0.12, 0.15), (0.03, 0.036), (0.0, 0.0)],
            other => other.size_ranges(),
        }
    }

    /// A random size: round kinds have width = length, and derived heights where the
    /// shape fixes them.
    pub fn random_size(self, rng: &mut Rng) -> [f64; 3] {
        self.random_size_in(CellStyle::Graspd, rng)
    }

    /// [`Kind::random_size`] with the cell style's proportions.
    pub fn random_size_in(self, style: CellStyle, rng: &mut Rng) -> [f64; 3] {
        let r = match style {
            CellStyle::Graspd => self.size_ranges(),
            CellStyle::Workshop => self.workshop_size_ranges(),
        };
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
