//! The scene file: reading TOML (or JSON by extension) with located errors, writing
//! TOML, and the checks a loaded scene must pass.

use std::path::Path;

use super::colours::colour_by_name;
use super::object::footprints_overlap;
use super::Scene;
use crate::sim::SimError;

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
        let sh = &self.shading;
        if sh.tint.iter().chain([sh.gloss, sh.specular, sh.gamma, sh.noise].iter()).any(|v| !v.is_finite() || *v < 0.0)
            || sh.gamma == 0.0
            || sh.gloss == 0.0
        {
            return Err(format!("shading: tint, gloss, specular, gamma and noise must be finite and >= 0 (gamma and gloss > 0), got {sh:?}"));
        }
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
}
