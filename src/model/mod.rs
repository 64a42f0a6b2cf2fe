//! Stage 2: VCoT-Grasp inference (detect → zoom-in crop → grasp).
//!
//! The model package (`models/export.py`) holds TorchScript pieces; this module
//! owns everything around them: preprocessing, prompts, embedding merge, masks,
//! the greedy loop with its KV cache, the crop rule and output decoding. The
//! pieces run on libtorch behind the `libtorch` feature; without it,
//! [`load`] answers [`ModelError::NoLibtorch`].

pub mod check;
pub mod decode;
pub mod kind_check;
pub mod manifest;
pub mod preprocess;
pub mod prompt;
pub mod remote;
#[cfg(feature = "libtorch")]
mod torch;

use std::path::{Path, PathBuf};
use std::time::Duration;

use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::grasp::GraspRect;

pub use decode::{CropRegion, PixelBox};
pub use manifest::{Head, Manifest, MaskConvention};

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("graspd was built without libtorch (rebuild with the default `libtorch` feature)")]
    NoLibtorch,
    /// The package's files disagree with its manifest or with graspd (the text says how).
    #[error("model package: {0}")]
    Package(String),
    #[error("model package: cannot read {}: {source}", path.display())]
    ManifestIo {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("model package: {}: {source}", path.display())]
    ManifestJson {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    /// Loading the tokenizer file (`path` set) or encoding/decoding with it.
    #[error("tokenizer: {}{source}", path.as_ref().map(|p| format!("{}: ", p.display())).unwrap_or_default())]
    Tokenizer {
        path: Option<PathBuf>,
        #[source]
        source: tokenizers::Error,
    },
    #[error("bad input: {0}")]
    BadInput(String),
    /// Turn 1 did not produce a valid box: the query fails, nothing moves.
    #[error("box decode failed: {0}")]
    BoxDecode(String),
    /// The model ran but its output cannot be a grasp: the query fails, nothing moves.
    #[error("bad model output: {0}")]
    BadOutput(String),
    #[error("libtorch: {0}")]
    Torch(String),
    /// The package's weights exceed `[model] memory_budget_mb`: refused before loading.
    #[error(
        "model package {}: its weights take {need_mb:.1} MiB, more than [model] memory_budget_mb = {budget_mb} MiB; \
         refused before loading (use the int8 package, or raise the budget if the machine has the memory)",
        package.display()
    )]
    OverBudget { package: PathBuf, need_mb: f64, budget_mb: f64 },
    /// The remote backend: the server or its answer failed; nothing is taken from it.
    #[error("model server {server}: {cause}")]
    Remote { server: String, cause: String },
}

/// Special token ids of the package's tokenizer (PaliGemma layout).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
pub struct TokenIds {
    pub pad: i64,
    pub eos: i64,
    pub bos: i64,
    pub newline: i64,
    pub image: i64,
    pub action: i64,
    pub loc0: i64,
    pub loc_count: i64,
    /// First grasp token of an LM head when it is not `<loc0000>`: the `LM_new` head's
    /// `<pos0000>` (its 1024 tokens follow `<action>`). Absent: the grasp is `<loc>` tokens.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grasp0: Option<i64>,
}

/// Where the VCoT query runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// This machine, on libtorch, from `[model] package`.
    #[default]
    Local,
    /// A Triton Inference Server, `[model.remote]` (see [`remote`]).
    Remote,
}

/// `[model]` in graspd.toml.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSettings {
    #[serde(default)]
    pub backend: Backend,
    /// Model package folder written by `models/export.py` (the local backend's).
    #[serde(default)]
    pub package: PathBuf,
    /// The remote backend's server and model.
    #[serde(default)]
    pub remote: Option<remote::RemoteSettings>,
    /// `cpu` or `cuda` (`cuda:N`).
    #[serde(default = "default_device")]
    pub device: String,
    /// Most memory the package's weights may take, MiB (absent: no limit). A package over
    /// it is refused before the arm session opens, so that an oversized model (the fp32 3B
    /// on a small workstation) fails at start with the figure instead of being killed for
    /// memory later, possibly mid-motion.
    #[serde(default)]
    pub memory_budget_mb: Option<f64>,
    /// A grasp whose centre lies outside the model's own box, grown by this fraction of
    /// the box's longer side on each side, is refused (see [`check`]).
    #[serde(default = "check::default_box_margin")]
    pub grasp_box_margin: f64,
    /// The kind check's package (`models/train_kind_check.py export`; see [`kind_check`]):
    /// a classifier, trained apart from the VCoT model, that reads the model's box and refuses
    /// a command whose box does not look like the kind it names. Absent: no kind check.
    #[serde(default)]
    pub kind_check: Option<PathBuf>,
    /// The kind check refuses a box whose probability of the named kind is below this.
    #[serde(default = "kind_check::default_min_probability")]
    pub kind_check_min_probability: f64,
}

fn default_device() -> String {
    "cpu".into()
}

impl ModelSettings {
    pub fn validate(&self) -> Vec<(String, String)> {
        let mut errs = Vec::new();
        match (self.backend, &self.remote) {
            (Backend::Local, _) if self.package.as_os_str().is_empty() => {
                errs.push(("package".into(), "must name a model package folder".into()));
            }
            (Backend::Local, Some(_)) => {
                errs.push((
                    "remote".into(),
                    "[model.remote] is set but backend is \"local\" (set backend = \"remote\")".into(),
                ));
            }
            (Backend::Remote, None) => {
                errs.push((
                    "backend".into(),
                    "\"remote\" needs a [model.remote] table (url, model_name, package_id)".into(),
                ));
            }
            (Backend::Remote, Some(r)) => {
                if !self.package.as_os_str().is_empty() {
                    errs.push((
                        "package".into(),
                        "the remote backend runs the server's package: leave package out".into(),
                    ));
                }
                if r.package_id.is_none() {
                    errs.push((
                        "remote.package_id".into(),
                        "must name the package the cell expects (models/triton_repo.py prints it)".into(),
                    ));
                }
                errs.extend(r.validate().into_iter().map(|(f, why)| (format!("remote.{f}"), why)));
            }
            (Backend::Local, None) => {}
        }
        let d = self.device.as_str();
        let cuda_ok = d.strip_prefix("cuda:").is_some_and(|n| n.parse::<usize>().is_ok());
        if d != "cpu" && d != "cuda" && !cuda_ok {
            errs.push(("device".into(), format!("`{d}` is not a device (cpu, cuda, cuda:N)")));
        }
        if let Some(b) = self.memory_budget_mb {
            if !(b.is_finite() && b > 0.0) {
                errs.push(("memory_budget_mb".into(), format!("{b} MiB must be a positive number")));
            }
        }
        let m = self.grasp_box_margin;
        if !(m.is_finite() && m >= 0.0) {
            errs.push(("grasp_box_margin".into(), format!("{m} must be 0 or more")));
        }
        let p = self.kind_check_min_probability;
        if !(p.is_finite() && (0.0..1.0).contains(&p)) {
            errs.push(("kind_check_min_probability".into(), format!("{p} must be in [0, 1)")));
        }
        if self.kind_check.as_ref().is_some_and(|k| k.as_os_str().is_empty()) {
            errs.push(("kind_check".into(), "must name a kind-check package folder (or be left out)".into()));
        }
        errs
    }

    /// What runs the query, for messages: the package folder, or the server, model and package id.
    pub fn describe(&self) -> String {
        match (self.backend, &self.remote) {
            (Backend::Remote, Some(r)) => {
                format!("{} model {} (package {})", r.url, r.model_name, r.package_id.as_deref().unwrap_or("as served"))
            }
            _ => self.package.display().to_string(),
        }
    }

    /// Refuses the package when its weights exceed `memory_budget_mb`; returns the weights'
    /// size in bytes. Reads only the manifest and the files' sizes: nothing is loaded.
    pub fn check_memory_budget(&self) -> Result<u64, ModelError> {
        if self.backend == Backend::Remote {
            return Ok(0); // the weights live on the server
        }
        let manifest = Manifest::load(&self.package)?;
        let bytes = manifest.resident_bytes(&self.package)?;
        match self.memory_budget_mb {
            Some(budget_mb) if bytes as f64 > budget_mb * MIB => {
                Err(ModelError::OverBudget { package: self.package.clone(), need_mb: bytes as f64 / MIB, budget_mb })
            }
            _ => Ok(bytes),
        }
    }
}

/// Bytes in a MiB, for the figures of `memory_budget_mb`.
pub(crate) const MIB: f64 = 1024.0 * 1024.0;

/// Wall time of each stage of one query (serialised in milliseconds).
#[derive(Debug, Clone, Default, Serialize)]
pub struct QueryTimings {
    #[serde(serialize_with = "as_ms")]
    pub preprocess: Duration,
    #[serde(serialize_with = "as_ms")]
    pub encode_image: Duration,
    #[serde(serialize_with = "as_ms")]
    pub detect: Duration,
    #[serde(serialize_with = "as_ms")]
    pub encode_crop: Duration,
    #[serde(serialize_with = "as_ms")]
    pub grasp: Duration,
    #[serde(serialize_with = "as_ms")]
    pub total: Duration,
}

fn as_ms<S: serde::Serializer>(d: &Duration, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_f64(d.as_secs_f64() * 1e3)
}

/// Everything one VCoT query produced, for logging, annotation and evaluation.
#[derive(Debug, Clone, Serialize)]
pub struct QueryOutput {
    pub object: String,
    /// Turn-1 generated ids (4 `<loc>` tokens when it worked).
    pub detect_ids: Vec<i64>,
    pub bbox: PixelBox,
    pub crop: CropRegion,
    /// MLP head: the 22 raw head outputs; LM head: empty.
    pub actions: Vec<f32>,
    /// LM head: the 5 generated ids; MLP head: empty.
    pub grasp_ids: Vec<i64>,
    /// In working-image pixels (working_size²).
    pub grasp: GraspRect,
    pub timings: QueryTimings,
}

impl QueryOutput {
    /// The `graspd infer --json` form: working-image pixels, integer grasp,
    /// only the head's own output field, timings in milliseconds.
    pub fn infer_json(&self, head: Head) -> serde_json::Value {
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        let t = &self.timings;
        let g = &self.grasp;
        let mut v = serde_json::json!({
            "detect_token_ids": self.detect_ids,
            "bbox_px": [self.bbox.x1, self.bbox.y1, self.bbox.x2, self.bbox.y2],
            "crop_px": [self.crop.left, self.crop.top, self.crop.right, self.crop.bottom],
            "head": head,
            "grasp": {"x": g.x as i64, "y": g.y as i64, "w": g.w as i64, "h": g.h as i64, "theta_deg": g.theta_deg},
            "timings_ms": {
                "preprocess": ms(t.preprocess), "encode_image": ms(t.encode_image), "detect": ms(t.detect),
                "encode_crop": ms(t.encode_crop), "grasp": ms(t.grasp), "total": ms(t.total),
            },
        });
        match head {
            Head::Mlp => v["actions"] = serde_json::json!(self.actions),
            Head::Lm => v["grasp_token_ids"] = serde_json::json!(self.grasp_ids),
        }
        v
    }
}

/// The model stage as the daemon and `eval` see it: a working image (already
/// `working_size`², see [`preprocess::working_image`]) and an object name in,
/// a grasp in working-image pixels out.
pub trait GraspModel: Send {
    fn working_size(&self) -> u32;
    fn head(&self) -> Head;
    fn query(&mut self, working: &RgbImage, object: &str) -> Result<QueryOutput, ModelError>;
    /// How generated tokens are read: `graspd eval --decode official` sets the official rule;
    /// the daemon keeps the default strict one.
    fn set_decode_rule(&mut self, _rule: decode::DecodeRule) {}
    /// Benchmarks only: when turn 1 decodes no valid box, turn 2 runs on this one, so that a
    /// random-weight package (whose greedy tokens are noise) still times both turns. The daemon
    /// and `eval` never set it; a query that used it keeps turn 1's real tokens.
    fn set_bench_fallback_box(&mut self, _fallback: Option<decode::PixelBox>) {}
    /// Whether the strict rule reads this answer's tokens too (an answer the official rule
    /// accepted may hold non-`<loc>` tokens). Models without tokens: yes.
    fn strict_reads(&self, _out: &QueryOutput) -> bool {
        true
    }
}

#[cfg(feature = "libtorch")]
pub use torch::{fast_kernel_calls, profile, use_fast_kernels, OpTime};

/// Loads a model package with libtorch.
#[cfg(feature = "libtorch")]
pub fn load(package: &Path, device: &str) -> Result<Box<dyn GraspModel>, ModelError> {
    Ok(Box::new(torch::TorchVcot::load(package, device)?))
}

/// Without libtorch there is no local model backend.
#[cfg(not(feature = "libtorch"))]
pub fn load(_package: &Path, _device: &str) -> Result<Box<dyn GraspModel>, ModelError> {
    Err(ModelError::NoLibtorch)
}

/// The configured model: the local package, or the remote server (not dialled yet: a server
/// that is down at start refuses commands until it is back).
pub fn open(settings: &ModelSettings) -> Result<Box<dyn GraspModel>, ModelError> {
    match (settings.backend, &settings.remote) {
        (Backend::Remote, Some(r)) => Ok(Box::new(remote::RemoteVcot::new(r.clone())?)),
        (Backend::Remote, None) => Err(ModelError::BadInput("backend = \"remote\" needs [model.remote]".into())),
        (Backend::Local, _) => load(&settings.package, &settings.device),
    }
}

/// A command line's `--model`: a package folder, `remote:grpc://HOST:PORT/MODEL[?package_id=ID]`,
/// or `remote` for the config's `[model.remote]`. A remote model is dialled here, so that a
/// command fails at once, naming the server, when it cannot be reached.
pub fn open_spec(spec: &str, device: &str, settings: &ModelSettings) -> Result<Box<dyn GraspModel>, ModelError> {
    let remote = if spec == "remote" {
        settings
            .remote
            .clone()
            .ok_or_else(|| ModelError::BadInput("--model remote: the config has no [model.remote]".into()))?
    } else if spec.starts_with("remote:") {
        remote::RemoteSettings::parse_spec(spec).map_err(ModelError::BadInput)?
    } else {
        return load(Path::new(spec), device);
    };
    let mut m = remote::RemoteVcot::new(remote)?;
    m.check()?;
    Ok(Box::new(m))
}

/// A scripted model for tests of the stages around inference (daemon, eval):
/// returns the queued outputs in order, and fails when none is left.
pub struct FakeModel {
    pub outputs: std::collections::VecDeque<Result<QueryOutput, ModelError>>,
    pub queries: Vec<String>,
}

impl FakeModel {
    pub fn new(outputs: Vec<Result<QueryOutput, ModelError>>) -> FakeModel {
        FakeModel { outputs: outputs.into(), queries: Vec::new() }
    }
}

impl GraspModel for FakeModel {
    fn working_size(&self) -> u32 {
        416
    }
    fn head(&self) -> Head {
        Head::Mlp
    }
    fn query(&mut self, working: &RgbImage, object: &str) -> Result<QueryOutput, ModelError> {
        if working.dimensions() != (416, 416) {
            return Err(ModelError::BadInput(format!("working image is {:?}, expected 416x416", working.dimensions())));
        }
        self.queries.push(object.to_string());
        self.outputs.pop_front().unwrap_or_else(|| Err(ModelError::BadOutput("fake model has no output left".into())))
    }
}
