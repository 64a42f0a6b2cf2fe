//! `manifest.json` of a model package, written by `models/export.py`. The runtime
//! trusts nothing implicit: token ids, sizes, mask convention and dtype all come
//! from here, and a package this runtime cannot run is refused at load time.

use std::path::Path;

use serde::Deserialize;

use super::{ModelError, TokenIds};

/// 2: `decoder.next_token` returns the greedy token (exact screened fp32 head).
/// 3: the modules may call graspd's own operators, listed in `custom_ops`.
pub const FORMAT_VERSION: u32 = 3;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Head {
    /// Released VCoT-Grasp: 22 `<action>` placeholders read by an MLP head.
    Mlp,
    /// `LM_pretrained`: the grasp as 5 greedy `<loc>` tokens.
    Lm,
}

/// Attention mask the export was traced with (VCoT fact sheet §6.4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MaskConvention {
    /// The prompt (images + text) attends both ways; generated tokens are causal.
    PrefixBidirectional,
    /// Causal over the whole sequence, image tokens included (how FA2 training ran).
    Causal,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Manifest {
    pub format_version: u32,
    pub head: Head,
    pub hidden_size: usize,
    pub vocab_size: usize,
    pub num_layers: usize,
    pub num_kv_heads: usize,
    pub head_dim: usize,
    pub image_tokens: usize,
    pub image_size: u32,
    pub working_size: u32,
    pub num_action_tokens: usize,
    pub angle_bins: usize,
    pub token_ids: TokenIds,
    pub mask: MaskConvention,
    pub attn_softcap: Option<f64>,
    pub final_softcap: Option<f64>,
    pub dtype: String,
    pub quantization: Option<String>,
    /// libtorch quantized engine the package's int8 weights are packed for at load time
    /// ("onednn", "x86", "fbgemm"); absent: leave libtorch's default.
    #[serde(default)]
    pub quant_engine: Option<String>,
    pub image_mean: [f32; 3],
    pub image_std: [f32; 3],
    #[serde(default)]
    pub source_checkpoint_sha256: Option<String>,
    /// graspd operators the TorchScript modules call ("graspd::gelu_tanh", "graspd::rms_norm",
    /// "graspd::rope"): the runtime must have each registered (src/model/kernels.cpp) before it
    /// loads them.
    #[serde(default)]
    pub custom_ops: Vec<String>,
}

impl Manifest {
    pub fn load(dir: &Path) -> Result<Manifest, ModelError> {
        let path = dir.join("manifest.json");
        let text = std::fs::read_to_string(&path)
            .map_err(|e| ModelError::Package(format!("cannot read {}: {e}", path.display())))?;
        let m: Manifest = serde_json::from_str(&text)
            .map_err(|e| ModelError::Package(format!("{}: {e}", path.display())))?;
        m.check().map_err(|msg| ModelError::Package(format!("{}: {msg}", path.display())))?;
        Ok(m)
    }

    fn check(&self) -> Result<(), String> {
        if self.format_version != FORMAT_VERSION {
            return Err(format!(
                "format_version {} is not supported (this graspd reads {FORMAT_VERSION}; re-export the package with models/export.py)",
                self.format_version
            ));
        }
        if self.head == Head::Mlp && self.num_action_tokens != 4 + self.angle_bins {
            return Err(format!(
                "num_action_tokens {} must be 4 + angle_bins ({})",
                self.num_action_tokens, self.angle_bins
            ));
        }
        let t = &self.token_ids;
        let vocab = self.vocab_size as i64;
        for (name, id) in [("bos", t.bos), ("eos", t.eos), ("newline", t.newline), ("image", t.image), ("action", t.action)] {
            if !(0..vocab).contains(&id) {
                return Err(format!("token_ids.{name} = {id} is outside the vocabulary ({vocab})"));
            }
        }
        if t.loc0 < 0 || t.loc0 + t.loc_count > vocab {
            return Err(format!("token_ids.loc0..+loc_count ({}..{}) is outside the vocabulary", t.loc0, t.loc0 + t.loc_count));
        }
        if self.working_size == 0 || self.image_size == 0 || self.image_tokens == 0 {
            return Err("working_size, image_size and image_tokens must be positive".into());
        }
        Ok(())
    }
}
