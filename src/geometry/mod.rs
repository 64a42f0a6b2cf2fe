//! Stage 3: pixel grasp → base-frame arm pose (intrinsics, hand-eye calibration).

// Provisional until the stage lands: accepts an empty section.
#[derive(Debug, Clone, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeometrySettings {}

impl GeometrySettings {
    pub fn validate(&self) -> Vec<(String, String)> {
        Vec::new()
    }
    pub fn resolve_paths(&mut self, _base: &std::path::Path) {}
}
