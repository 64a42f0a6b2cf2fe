//! Operator commands: text, push-to-talk button, voice.

// Provisional until the stage lands: accepts an empty section.
#[derive(Debug, Clone, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommandSettings {}

impl CommandSettings {
    pub fn validate(&self) -> Vec<(String, String)> {
        Vec::new()
    }
    pub fn resolve_paths(&mut self, _base: &std::path::Path) {}
}
