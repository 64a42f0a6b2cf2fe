//! How the cell looks apart from its objects: the table-top pattern and colours, and the
//! light.

use serde::{Deserialize, Serialize};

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
