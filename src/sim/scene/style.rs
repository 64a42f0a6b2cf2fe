//! How the cell looks apart from its objects: the table-top pattern and colours, the
//! light, the shading, and the cell's style (graspd's own, or a domain-shifted one).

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
    // Only in the workshop style.
    Concrete,
    Steel,
    Plywood,
}

pub const SEEN_PATTERNS: [Pattern; 4] = [Pattern::Wood, Pattern::Laminate, Pattern::Mat, Pattern::Linen];
pub const UNSEEN_PATTERNS: [Pattern; 3] = [Pattern::Checker, Pattern::Marble, Pattern::Weave];
pub const WORKSHOP_PATTERNS: [Pattern; 3] = [Pattern::Concrete, Pattern::Steel, Pattern::Plywood];

/// How the simulator draws a cell (`[sim] style`). `graspd`: the style every shipped model and
/// kind check was trained on. `workshop`: a domain-shifted cell that stands for a real one none
/// of them saw: other table tops (concrete, brushed steel, plywood), tinted and lower light,
/// glossier objects, a camera with another tone curve and more noise, other object proportions;
/// its config (firmware_config/cell-workshop.toml) adds a wider lens and a higher camera.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CellStyle {
    #[default]
    Graspd,
    Workshop,
}

impl CellStyle {
    pub fn name(self) -> &'static str {
        match self {
            CellStyle::Graspd => "graspd",
            CellStyle::Workshop => "workshop",
        }
    }
}

/// How surfaces take the light, and the camera's response. The default is graspd's style, as
/// every scene was drawn before styles existed (a scene file without `[shading]` still is).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Shading {
    /// The light's colour (multiplies direct and ambient light per channel).
    pub tint: [f64; 3],
    /// Specular exponent (higher: smaller, sharper highlights).
    pub gloss: f64,
    /// Specular strength, times each paint's own.
    pub specular: f64,
    /// The camera's tone curve: output = 255 (linear / 255)^gamma (1: none; below 1: brighter
    /// shadows, flatter contrast).
    pub gamma: f64,
    /// Sensor noise amplitude, 0-255 units peak to peak.
    pub noise: f64,
}

impl Default for Shading {
    fn default() -> Self {
        Shading { tint: [1.0, 1.0, 1.0], gloss: 24.0, specular: 1.0, gamma: 1.0, noise: 6.0 }
    }
}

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
