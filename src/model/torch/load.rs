//! Loading a model package: the device, the quantized engine and graspd's operators,
//! the three TorchScript modules, and the probe that checks the manifest against what the
//! modules take and return.

use std::path::Path;

use image::RgbImage;
use tch::{CModule, Device, IValue, Kind, Tensor};

use super::kernels::check_custom_ops;
use super::message::libtorch_message;
use super::packed::release_packed_originals;
use super::qengine::set_quant_engine;
use super::TorchVcot;
use crate::model::decode::{ActionDtype, DecodeRule};
use crate::model::manifest::EMBED_ROWS;
use crate::model::prompt::Prompter;
use crate::model::{Manifest, ModelError};

fn parse_device(d: &str) -> Result<Device, ModelError> {
    let dev = match d {
        "cpu" => return Ok(Device::Cpu),
        "cuda" => Device::Cuda(0),
        _ => match d.strip_prefix("cuda:").and_then(|n| n.parse().ok()) {
            Some(n) => Device::Cuda(n),
            None => return Err(ModelError::Package(format!("unknown device `{d}`"))),
        },
    };
    if !tch::Cuda::is_available() {
        return Err(ModelError::Package(format!("device `{d}` requested but CUDA is not available to libtorch")));
    }
    Ok(dev)
}

/// Held while a package loads. The quantized engine is process-wide: a package loading on another
/// thread must not switch it between this one's selection and its weights being packed (and
/// freed: release_packed_originals asks the engine).
pub(super) static LOADING: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// An int8 package's embedding rows (raw i8, vocab_size x hidden_size) mapped from their file,
/// copy-on-write: nothing is read until a lookup touches a row, and a read-only package loads.
fn map_embed_rows(path: &Path, manifest: &Manifest, device: Device) -> Result<Tensor, ModelError> {
    let (v, d) = (manifest.vocab_size as i64, manifest.hidden_size as i64);
    let len = std::fs::metadata(path).map_err(|source| ModelError::ManifestIo { path: path.to_owned(), source })?.len();
    if len != (v * d) as u64 {
        return Err(ModelError::Package(format!(
            "{}: {len} bytes, but files.{EMBED_ROWS} must hold vocab_size x hidden_size = {v} x {d} int8 rows",
            path.display()
        )));
    }
    if device != Device::Cpu {
        return Err(ModelError::Package(format!("files.{EMBED_ROWS}: int8 packages run on the CPU only")));
    }
    let name =
        path.to_str().ok_or_else(|| ModelError::Package(format!("{}: the path is not UTF-8", path.display())))?;
    let rows = Tensor::f_from_file(name, false, v * d, (Kind::Int8, Device::Cpu)).map_err(|e| {
        ModelError::Package(format!("cannot map {}: {}", path.display(), libtorch_message(&e.to_string())))
    })?;
    Ok(rows.view([v, d]))
}

impl TorchVcot {
    pub fn load(package: &Path, device: &str) -> Result<TorchVcot, ModelError> {
        let manifest = Manifest::load(package)?;
        let prompter = Prompter::load(&manifest.file(package, "tokenizer")?, &manifest)?;
        let device = parse_device(device)?;
        // The profiling executor makes the first calls take seconds for no
        // steady-state gain on these graphs (measured: docs/benchmarks.md).
        tch::jit::set_graph_executor_optimize(false);
        let _loading = LOADING.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(engine) = &manifest.quant_engine {
            set_quant_engine(engine)?;
        }
        check_custom_ops(&manifest)?;
        let load = |role: &str| -> Result<CModule, ModelError> {
            let path = manifest.file(package, role)?;
            let mut m = CModule::load_on_device(&path, device).map_err(|e| {
                ModelError::Package(format!(
                    "cannot load {} ({role}): {}",
                    path.display(),
                    libtorch_message(&e.to_string())
                ))
            })?;
            m.set_eval();
            // Before the probe, so that it and every query run on what stays resident.
            release_packed_originals(&mut m)?;
            Ok(m)
        };
        let embed_rows = match manifest.files.get(EMBED_ROWS) {
            Some(_) => Some(map_embed_rows(&manifest.file(package, EMBED_ROWS)?, &manifest, device)?),
            None => None,
        };
        let model = TorchVcot {
            decode_rule: DecodeRule::Strict,
            bench_fallback_box: None,
            action_dtype: ActionDtype::from_manifest(&manifest.dtype)?,
            encode_images: load("encode_images")?,
            embed_tokens: load("embed_tokens")?,
            embed_rows,
            decoder: load("decoder")?,
            manifest,
            prompter,
            device,
        };
        model.probe()?;
        Ok(model)
    }

    /// Checks the manifest against what the modules themselves say, with one token through
    /// the embedding, one grey image through the vision tower and one decoder step (a
    /// fraction of a query), so that a
    /// manifest that disagrees with its modules is refused at load time, naming the field,
    /// instead of failing inside every query.
    fn probe(&self) -> Result<(), ModelError> {
        let _guard = tch::no_grad_guard();
        let m = &self.manifest;
        let bad =
            |msg: String| ModelError::Package(format!("manifest.json disagrees with the package's modules: {msg}"));
        let last = m.vocab_size as i64 - 1;
        let e = self
            .embed_ids(Tensor::from_slice(&[m.token_ids.bos, last]).view([1, 2]).to_device(self.device))
            .map_err(|e| {
                bad(format!(
                    "vocab_size = {}: embed_tokens.pt cannot embed token {last} ({})",
                    m.vocab_size,
                    libtorch_message(&e.to_string())
                ))
            })?;
        if e.size() != [1, 2, m.hidden_size as i64] {
            return Err(bad(format!(
                "hidden_size = {}: embed_tokens.pt gives embeddings of shape {:?}",
                m.hidden_size,
                e.size()
            )));
        }
        // One image through the vision tower: image_size in, image_tokens × hidden_size out.
        let grey = RgbImage::from_pixel(m.image_size, m.image_size, image::Rgb([128, 128, 128]));
        let _features = self.encode(&[&grey]).map_err(|e| {
            bad(format!(
                "image_size = {}, image_tokens = {}, hidden_size = {}: {}",
                m.image_size,
                m.image_tokens,
                m.hidden_size,
                match e {
                    ModelError::Torch(t) | ModelError::BadOutput(t) => t,
                    other => other.to_string(),
                }
            ))
        })?;
        let empty = Tensor::zeros(
            [m.num_layers as i64, 1, m.num_kv_heads as i64, 0, m.head_dim as i64],
            (Kind::Float, self.device),
        );
        let one = e.narrow(1, 0, 1);
        // The token itself is not judged here (a model may be refused per query for its
        // output); only the shapes of what the decoder takes and returns.
        let out = self
            .decoder
            .method_is(
                "next_token_visible",
                &[one, self.positions(1, 1), empty.shallow_clone(), empty].map(IValue::Tensor),
            )
            .map_err(|e| {
                bad(format!(
                    "num_layers = {}, num_kv_heads = {}, head_dim = {} (the KV cache decoder.pt takes): {}",
                    m.num_layers,
                    m.num_kv_heads,
                    m.head_dim,
                    libtorch_message(&e.to_string())
                ))
            })?;
        let k = match out {
            IValue::Tuple(parts) if parts.len() == 3 => match &parts[1] {
                IValue::Tensor(k) => k.shallow_clone(),
                _ => return Err(bad("decoder.next_token_visible returns no KV tensor".into())),
            },
            _ => return Err(bad("decoder.next_token_visible does not return (token, keys, values)".into())),
        };
        let want = [m.num_layers as i64, 1, m.num_kv_heads as i64, 1, m.head_dim as i64];
        if k.size() != want {
            let names = ["num_layers", "batch", "num_kv_heads", "tokens", "head_dim"];
            let field = names
                .iter()
                .zip(k.size().iter().zip(want))
                .find(|(_, (a, b))| **a != *b)
                .map_or("KV cache", |(n, _)| *n);
            return Err(bad(format!(
                "{field}: decoder.pt returns a KV cache of shape {:?}, the manifest says {want:?}",
                k.size()
            )));
        }
        Ok(())
    }
}
