//! Stage 4: the arm and gripper over Kinova's Kortex protocol, behind a safety envelope.

// Provisional until the stage lands: accepts an empty section.
#[derive(Debug, Clone, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmSettings {}

impl ArmSettings {
    pub fn validate(&self) -> Vec<(String, String)> {
        Vec::new()
    }
    pub fn resolve_paths(&mut self, _base: &std::path::Path) {}
}
