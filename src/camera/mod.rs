//! Stage 1: frames from the camera (V4L2) or from a recording.

// Provisional until the stage lands: accepts an empty section.
#[derive(Debug, Clone, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSettings {}

impl CameraSettings {
    pub fn validate(&self) -> Vec<(String, String)> {
        Vec::new()
    }
    pub fn resolve_paths(&mut self, _base: &std::path::Path) {}
}
