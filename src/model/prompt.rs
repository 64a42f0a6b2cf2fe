//! Prompt token sequences for both turns (docs/spec/vcot-inference.md §2.2, §4.1):
//! `<image>`×n · `<bos>` · text · [`<action>`×22] · `\n`. The tokenizer adds no
//! special tokens of its own; `<bos>` and `\n` are placed here.

use std::path::Path;

use super::{Head, Manifest, ModelError, TokenIds};

pub struct Prompter {
    tokenizer: tokenizers::Tokenizer,
    ids: TokenIds,
    image_tokens: usize,
    action_tokens: usize,
    head: Head,
}

impl Prompter {
    /// `path`: the package's tokenizer file (`Manifest::file(package, "tokenizer")`).
    pub fn load(path: &Path, manifest: &Manifest) -> Result<Prompter, ModelError> {
        let tokenizer = tokenizers::Tokenizer::from_file(path)
            .map_err(|source| ModelError::Tokenizer { path: Some(path.to_owned()), source })?;
        Ok(Prompter {
            tokenizer,
            ids: manifest.token_ids,
            image_tokens: manifest.image_tokens,
            action_tokens: manifest.num_action_tokens,
            head: manifest.head,
        })
    }

    fn text(&self, text: &str) -> Result<Vec<i64>, ModelError> {
        let enc = self.tokenizer.encode(text, false).map_err(|source| ModelError::Tokenizer { path: None, source })?;
        Ok(enc.get_ids().iter().map(|&i| i as i64).collect())
    }

    fn build(&self, images: usize, text: &str, actions: usize) -> Result<Vec<i64>, ModelError> {
        let mut ids = vec![self.ids.image; images * self.image_tokens];
        ids.push(self.ids.bos);
        ids.extend(self.text(text)?);
        ids.extend(std::iter::repeat_n(self.ids.action, actions));
        ids.push(self.ids.newline);
        Ok(ids)
    }

    /// The text of generated ids, special tokens kept (the official `decode(..,
    /// skip_special_tokens=False)`), for the official decoding rule.
    pub fn decode(&self, ids: &[i64]) -> Result<String, ModelError> {
        let ids: Vec<u32> = ids.iter().map(|&i| u32::try_from(i).unwrap_or(u32::MAX)).collect();
        self.tokenizer.decode(&ids, false).map_err(|source| ModelError::Tokenizer { path: None, source })
    }

    /// Turn 1: one image, `detect {object}`.
    pub fn detect(&self, object: &str) -> Result<Vec<i64>, ModelError> {
        self.build(1, &format!("detect {object}"), 0)
    }

    /// Turn 2: the working image and the crop, `grasp the {object}`, and for the
    /// MLP head the `<action>` placeholders it reads.
    pub fn grasp(&self, object: &str) -> Result<Vec<i64>, ModelError> {
        let actions = if self.head == Head::Mlp { self.action_tokens } else { 0 };
        self.build(2, &format!("grasp the {object}"), actions)
    }
}

/// Refuses object names that cannot be a prompt: empty, control characters,
/// or long enough to be a pasted paragraph.
pub fn check_object(object: &str) -> Result<&str, ModelError> {
    let o = object.trim();
    if o.is_empty() {
        return Err(ModelError::BadInput("object name is empty".into()));
    }
    if o.chars().any(|c| c.is_control()) {
        return Err(ModelError::BadInput("object name contains control characters".into()));
    }
    if o.chars().count() > 64 {
        return Err(ModelError::BadInput(format!("object name is {} characters long (max 64)", o.chars().count())));
    }
    Ok(o)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Decided (issue 16): leading and trailing spaces are trimmed. The official prompt keeps
    /// them, which adds a `▁` token no training prompt had (names come from clean CSV fields);
    /// for spoken or typed commands they are noise. Inner spaces stay (`cutting board`).
    #[test]
    fn object_names_are_trimmed_not_changed_inside() {
        assert_eq!(check_object("  cup ").unwrap(), "cup");
        assert_eq!(check_object("\tcutting board\u{a0}").unwrap(), "cutting board");
        assert_eq!(check_object("red  cup").unwrap(), "red  cup");
        assert!(check_object("   ").is_err());
        assert!(check_object("cup\nmug").is_err());
    }
}
