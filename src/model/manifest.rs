//! `manifest.json` of a model package, written by `models/export.py`. The runtime
//! trusts nothing implicit: token ids, sizes, mask convention and dtype all come
//! from here, and a package this runtime cannot run is refused at load time.

use std::collections::BTreeMap;
use std::path::{Component, Path, PathBuf};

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

/// Attention mask the export was traced with (docs/spec/vcot-inference.md §6.4).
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
    /// The package's files by role (`encode_images`, `embed_tokens`, `decoder`, `tokenizer`,
    /// and for int8 packages `embed_rows`), relative to the package folder and confined to it.
    pub files: BTreeMap<String, String>,
}

/// The files every package has, by their role in `files`.
pub const FILE_ROLES: [&str; 4] = ["encode_images", "embed_tokens", "decoder", "tokenizer"];

/// The role of int8 packages' embedding rows (raw i8, vocab_size x hidden_size), which the
/// runtime maps from the file and passes to `embed_tokens` (models/vcot/export.py).
pub const EMBED_ROWS: &str = "embed_rows";

/// Upper bounds on the manifest's sizes: each is several times the released model's
/// (hidden 2304, vocabulary 257 216, 26 layers, 4 KV heads of 256, 256 image tokens at
/// 224², a 416 working image, 18 angle bins). Beyond them a value is a corrupt or hostile
/// manifest, and would be an allocation the size of the value before any module runs.
const LIMITS: [(&str, usize); 11] = [
    ("hidden_size", 65_536),
    ("vocab_size", 4_194_304),
    ("num_layers", 1024),
    ("num_kv_heads", 1024),
    ("head_dim", 4096),
    ("image_tokens", 16_384),
    ("image_size", 4096),
    ("working_size", 4096),
    ("num_action_tokens", 4096),
    ("angle_bins", 3600),
    ("custom_ops", 64),
];

/// What `models/export.py` names the manifest until its parity check passes: graspd refuses it.
const UNVERIFIED: &str = "manifest.unverified.json";

impl Manifest {
    pub fn load(dir: &Path) -> Result<Manifest, ModelError> {
        let path = dir.join("manifest.json");
        // A manifest is ~1 kB; refuse to read a huge file into memory.
        let io = |source| ModelError::ManifestIo { path: path.clone(), source };
        let unverified = dir.join(UNVERIFIED);
        if !path.exists() && unverified.exists() {
            return Err(ModelError::Package(format!(
                "{}: the export's parity check failed or did not finish (its manifest is still {UNVERIFIED}); \
                 re-export the package",
                dir.display()
            )));
        }
        let len = std::fs::metadata(&path).map_err(io)?.len();
        if len > 1 << 20 {
            return Err(ModelError::Package(format!(
                "{}: {len} bytes is not a manifest (at most 1 MiB)",
                path.display()
            )));
        }
        let text = std::fs::read_to_string(&path).map_err(io)?;
        Self::parse(&text, &path)
    }

    /// Parses and checks a manifest's text (`path` only names it in messages).
    pub fn parse(text: &str, path: &Path) -> Result<Manifest, ModelError> {
        let m: Manifest =
            serde_json::from_str(text).map_err(|source| ModelError::ManifestJson { path: path.to_owned(), source })?;
        m.check().map_err(|msg| ModelError::Package(format!("{}: {msg}", path.display())))?;
        Ok(m)
    }

    /// Bytes the package's files take once loaded: the sum of their sizes on disk. A
    /// TorchScript archive stores its tensors uncompressed, so its size is its weights'
    /// resident size to within the (small) code records; the tokenizer counts too. An upper
    /// bound: int8 packages' `embed_rows` count whole, though only the rows read are resident.
    pub fn resident_bytes(&self, package: &Path) -> Result<u64, ModelError> {
        let mut total = 0;
        for role in self.files.keys() {
            let path = self.file(package, role)?;
            let meta =
                std::fs::metadata(&path).map_err(|source| ModelError::ManifestIo { path: path.clone(), source })?;
            total += meta.len();
        }
        Ok(total)
    }

    /// The file of `role` inside `package`: relative, without `..`, and (once symlinks are
    /// resolved) still inside the package folder.
    pub fn file(&self, package: &Path, role: &str) -> Result<PathBuf, ModelError> {
        let bad = |why: String| {
            ModelError::Package(format!("{}: files.{role}: {why}", package.join("manifest.json").display()))
        };
        let rel = self.files.get(role).ok_or_else(|| bad("missing".into()))?;
        check_relative(rel).map_err(bad)?;
        let path = package.join(rel);
        let (real, root) = (path.canonicalize(), package.canonicalize());
        match (real, root) {
            (Ok(real), Ok(root)) if !real.starts_with(&root) => Err(bad(format!(
                "`{rel}` resolves to {}, outside the package folder {}",
                real.display(),
                root.display()
            ))),
            (Err(e), _) => Err(bad(format!("cannot open {}: {e}", path.display()))),
            _ => Ok(path),
        }
    }

    /// Bytes the KV cache and the prompt's activations need for one query, roughly: what
    /// the machine must hold beyond the weights.
    pub fn working_memory_bytes(&self) -> u128 {
        let tokens = 2 * self.image_tokens as u128 + 64 + self.num_action_tokens as u128;
        let kv = 2 * self.num_layers as u128 * self.num_kv_heads as u128 * self.head_dim as u128 * tokens * 4;
        let activations = 8 * tokens * self.hidden_size as u128 * 4;
        let pixels = 3 * (self.working_size as u128).pow(2) + 4 * 3 * (self.image_size as u128).pow(2);
        kv + activations + pixels
    }

    fn check(&self) -> Result<(), String> {
        if self.format_version != FORMAT_VERSION {
            return Err(format!(
                "format_version {} is not supported (this graspd reads {FORMAT_VERSION}; re-export the package with models/export.py)",
                self.format_version
            ));
        }
        let values = [
            self.hidden_size,
            self.vocab_size,
            self.num_layers,
            self.num_kv_heads,
            self.head_dim,
            self.image_tokens,
            self.image_size as usize,
            self.working_size as usize,
            self.num_action_tokens,
            self.angle_bins,
            self.custom_ops.len(),
        ];
        for ((name, max), v) in LIMITS.iter().zip(values) {
            let min = if *name == "custom_ops" { 0 } else { 1 };
            if v < min || v > *max {
                return Err(format!("{name} = {v} is outside {min}..={max}"));
            }
        }
        if self.head == Head::Lm && self.num_action_tokens != 0 && self.num_action_tokens != 4 + self.angle_bins {
            return Err(format!(
                "num_action_tokens {} must be 0 or 4 + angle_bins for an LM head",
                self.num_action_tokens
            ));
        }
        let need = self.working_memory_bytes();
        if let Some(total) = physical_memory_bytes() {
            if need > total as u128 / 2 {
                return Err(format!(
                    "num_layers × num_kv_heads × head_dim × image_tokens need ~{} MiB per query, more than half of this machine's {} MiB",
                    need >> 20,
                    total >> 20
                ));
            }
        }
        for (name, v) in [("attn_softcap", self.attn_softcap), ("final_softcap", self.final_softcap)] {
            if let Some(c) = v {
                if !(c.is_finite() && c > 0.0) {
                    return Err(format!("{name} = {c} must be a positive number or null"));
                }
            }
        }
        if !matches!(self.dtype.as_str(), "fp32" | "bf16") {
            return Err(format!("dtype `{}` is not fp32 or bf16", self.dtype));
        }
        if let Some(q) = &self.quantization {
            if q != "dynamic_int8" {
                return Err(format!("quantization `{q}` is not dynamic_int8 or null"));
            }
        }
        for (name, v) in [("image_mean", &self.image_mean), ("image_std", &self.image_std)] {
            if v.iter().any(|x| !x.is_finite() || x.abs() > 1e3) {
                return Err(format!("{name} {v:?} must be finite numbers"));
            }
        }
        if self.image_std.iter().any(|x| *x <= 0.0) {
            return Err(format!("image_std {:?} must be positive (it divides every pixel)", self.image_std));
        }
        for role in FILE_ROLES {
            let rel = self.files.get(role).ok_or_else(|| format!("files.{role} is missing"))?;
            check_relative(rel).map_err(|why| format!("files.{role}: {why}"))?;
        }
        if let Some(rel) = self.files.get(EMBED_ROWS) {
            check_relative(rel).map_err(|why| format!("files.{EMBED_ROWS}: {why}"))?;
        }
        if let Some(extra) = self.files.keys().find(|k| !FILE_ROLES.contains(&k.as_str()) && *k != EMBED_ROWS) {
            return Err(format!("files.{extra} is not a package file role ({}, {EMBED_ROWS})", FILE_ROLES.join(", ")));
        }
        if self.head == Head::Mlp && self.num_action_tokens != 4 + self.angle_bins {
            return Err(format!(
                "num_action_tokens {} must be 4 + angle_bins ({})",
                self.num_action_tokens, self.angle_bins
            ));
        }
        let t = &self.token_ids;
        let vocab = self.vocab_size as i64;
        for (name, id) in
            [("bos", t.bos), ("eos", t.eos), ("newline", t.newline), ("image", t.image), ("action", t.action)]
        {
            if !(0..vocab).contains(&id) {
                return Err(format!("token_ids.{name} = {id} is outside the vocabulary ({vocab})"));
            }
        }
        // Bounded first: loc0 + loc_count must not overflow.
        if !(2..=65_536).contains(&t.loc_count) {
            return Err(format!("token_ids.loc_count = {} is outside 2..=65536", t.loc_count));
        }
        if t.loc0 < 0 || t.loc0 > vocab || t.loc0 + t.loc_count > vocab {
            return Err(format!(
                "token_ids.loc0..+loc_count ({}..{}) is outside the vocabulary",
                t.loc0,
                t.loc0.saturating_add(t.loc_count)
            ));
        }
        if let Some(g) = t.grasp0 {
            if g < 0 || g > vocab || g + t.loc_count > vocab {
                return Err(format!(
                    "token_ids.grasp0..+loc_count ({g}..{}) is outside the vocabulary",
                    g.saturating_add(t.loc_count)
                ));
            }
        }
        for (name, id) in [("pad", t.pad)] {
            if !(0..vocab).contains(&id) {
                return Err(format!("token_ids.{name} = {id} is outside the vocabulary ({vocab})"));
            }
        }
        if t.image == t.action
            || (t.loc0..t.loc0 + t.loc_count).contains(&t.image)
            || (t.loc0..t.loc0 + t.loc_count).contains(&t.action)
        {
            return Err("token_ids.image, token_ids.action and the <loc> range must be distinct tokens".into());
        }
        // LM_new's grasp tokens: as many as <loc>, inside the vocabulary, clear of the others.
        if let Some(g) = t.grasp0 {
            if self.head != Head::Lm {
                return Err("token_ids.grasp0 is for an LM head's grasp tokens, and this package's head is mlp".into());
            }
            if g < 0 || g > vocab || g + t.loc_count > vocab {
                return Err(format!(
                    "token_ids.grasp0..+loc_count ({g}..{}) is outside the vocabulary",
                    g.saturating_add(t.loc_count)
                ));
            }
            let r = g..g + t.loc_count;
            if r.contains(&t.image) || r.contains(&t.action) || (g < t.loc0 + t.loc_count && t.loc0 < g + t.loc_count) {
                return Err("token_ids.grasp0's range must not overlap <image>, <action> or the <loc> range".into());
            }
        }
        Ok(())
    }
}

/// A package-relative path: not empty, not absolute, no `..`.
fn check_relative(rel: &str) -> Result<(), String> {
    let p = Path::new(rel);
    if rel.is_empty() || rel.contains('\0') {
        return Err(format!("{rel:?} is not a file name"));
    }
    if p.is_absolute()
        || p.components().any(|c| matches!(c, Component::ParentDir | Component::RootDir | Component::Prefix(_)))
    {
        return Err(format!("`{rel}` leaves the package folder (paths must be relative, without ..)"));
    }
    Ok(())
}

/// Physical memory of this machine, from sysconf.
fn physical_memory_bytes() -> Option<u64> {
    // SAFETY: sysconf has no preconditions.
    let (pages, size) = unsafe { (libc::sysconf(libc::_SC_PHYS_PAGES), libc::sysconf(libc::_SC_PAGE_SIZE)) };
    (pages > 0 && size > 0).then(|| pages as u64 * size as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unverified_package_is_refused_with_the_reason() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(UNVERIFIED), "{}").unwrap();
        let err = Manifest::load(dir.path()).unwrap_err().to_string();
        assert!(err.contains("parity check failed or did not finish"), "{err}");
    }
}
