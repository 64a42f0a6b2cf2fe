//! The VCoT query on libtorch: TorchScript pieces from the model package, with
//! the prompt assembly, embedding merge, masks and greedy KV-cache loop here.

use std::path::Path;
use std::time::Instant;

use image::RgbImage;
use tch::{CModule, Device, IValue, Kind, Tensor};

use super::decode::{self, ActionDtype, DecodeRule, PixelBox};
use super::prompt::{self, Prompter};
use super::{preprocess, GraspModel, Head, Manifest, MaskConvention, ModelError, QueryOutput, QueryTimings};

/// Additive mask value for blocked positions (softmax weight exactly 0).
const BLOCKED: f64 = -1e30;

fn torch_err(e: tch::TchError) -> ModelError {
    ModelError::Torch(libtorch_message(&e.to_string()))
}

/// libtorch's error text as one line: its own message without the C++ backtrace it
/// appends ("Exception raised from … frame #0 …", whatever RUST_BACKTRACE says) and, for a
/// TorchScript failure, the error the interpreter re-raised rather than its traceback.
pub(crate) fn libtorch_message(text: &str) -> String {
    let mut t = text;
    for cut in ["Exception raised from", "\nframe #"] {
        if let Some(i) = t.find(cut) {
            t = &t[..i];
        }
    }
    if t.contains("Traceback of TorchScript") {
        if let Some(i) = t.rfind("RuntimeError: ") {
            t = &t[i + "RuntimeError: ".len()..];
        }
    }
    let t = t.trim().trim_start_matches("Internal torch error:").trim();
    let mut line = t.split_whitespace().collect::<Vec<_>>().join(" ");
    if line.chars().count() > 400 {
        line = line.chars().take(400).collect::<String>() + "…";
    }
    if line.is_empty() {
        "libtorch gave no message".into()
    } else {
        line
    }
}

pub struct TorchVcot {
    manifest: Manifest,
    prompter: Prompter,
    device: Device,
    encode_images: CModule,
    embed_tokens: CModule,
    /// `forward`: prefill / cached step; MLP packages add a `grasp` method (turn 2
    /// with the action head) over the same weights.
    decoder: CModule,
    decode_rule: DecodeRule,
    /// The package's dtype: the official decoding multiplies the actions in it.
    action_dtype: ActionDtype,
}

extern "C" {
    /// src/model/qengine.cpp: 0 ok, 1 engine not supported by this libtorch, 2 exception.
    fn graspd_set_qengine(id: i32) -> i32;
    /// src/model/kernels.cpp: 1 when the operator ("graspd::rms_norm") is registered.
    fn graspd_has_op(name: *const std::ffi::c_char) -> i32;
    fn graspd_use_fast_kernels(on: i32);
    fn graspd_fast_kernel_calls(name: *const std::ffi::c_char) -> i64;
    /// src/model/profiler.cpp: libtorch's CPU profiler.
    fn graspd_profile_start() -> i32;
    fn graspd_profile_stop(buf: *mut std::ffi::c_char, cap: usize) -> usize;
}

/// One operator in a libtorch profile: how often it ran and its summed inclusive time (an op's
/// time includes the ops it calls, so `aten::linear` holds its `aten::addmm`).
#[derive(Debug, Clone, PartialEq)]
pub struct OpTime {
    pub name: String,
    pub calls: u64,
    pub total: std::time::Duration,
}

/// Runs `f` under libtorch's CPU profiler (what torch.profiler uses in Python) and returns its
/// result with the operators that ran, by name. One profile at a time per process; the
/// profiler's own cost (a few microseconds per op) is in the times.
pub fn profile<T>(f: impl FnOnce() -> T) -> Result<(T, Vec<OpTime>), ModelError> {
    // SAFETY: no arguments; the function catches every C++ exception.
    if unsafe { graspd_profile_start() } != 0 {
        return Err(ModelError::Torch("libtorch's profiler did not start (is another profile running?)".into()));
    }
    let out = f();
    let mut buf = vec![0u8; 1 << 20];
    // SAFETY: buf holds cap bytes; the function writes at most cap, NUL included.
    let need = unsafe { graspd_profile_stop(buf.as_mut_ptr().cast(), buf.len()) };
    if need >= buf.len() {
        return Err(ModelError::Torch(format!("profile of {need} bytes does not fit its buffer")));
    }
    let text = String::from_utf8_lossy(&buf[..need]);
    if let Some(reason) = text.strip_prefix('!') {
        return Err(ModelError::Torch(format!("libtorch's profiler: {reason}")));
    }
    let ops = text
        .lines()
        .filter_map(|line| {
            let mut f = line.rsplitn(3, '\t');
            let ns: u64 = f.next()?.parse().ok()?;
            let calls: u64 = f.next()?.parse().ok()?;
            Some(OpTime { name: f.next()?.to_string(), calls, total: std::time::Duration::from_nanos(ns) })
        })
        .collect();
    Ok((out, ops))
}

/// Whether graspd's operators run graspd's kernels (the default) or ATen's (also set by
/// `GRASPD_KERNELS=aten` in the environment): process-wide, for benchmarks and parity hunts.
pub fn use_fast_kernels(on: bool) {
    // SAFETY: stores a flag.
    unsafe { graspd_use_fast_kernels(on as i32) }
}

/// How many calls of graspd operator `op` ("graspd::rms_norm") ran graspd's own kernel in this
/// process so far (not ATen's fallback); None for an op without one.
pub fn fast_kernel_calls(op: &str) -> Option<u64> {
    let name = std::ffi::CString::new(op).ok()?;
    // SAFETY: a NUL-terminated string that outlives the call; the function reads one atomic.
    u64::try_from(unsafe { graspd_fast_kernel_calls(name.as_ptr()) }).ok()
}

/// Every graspd operator the package calls (`custom_ops`) must be registered in this process.
fn check_custom_ops(manifest: &Manifest) -> Result<(), ModelError> {
    for op in &manifest.custom_ops {
        let name = std::ffi::CString::new(op.as_str())
            .map_err(|_| ModelError::Package(format!("custom_ops: `{op}` is not an operator name")))?;
        // SAFETY: a NUL-terminated string that outlives the call; the function catches every C++ exception.
        if unsafe { graspd_has_op(name.as_ptr()) } != 1 {
            return Err(ModelError::Package(format!(
                "the package calls operator `{op}`, which this graspd does not provide (re-export the package \
                 with the models/export.py of this graspd)"
            )));
        }
    }
    Ok(())
}

/// Select the quantized engine before loading a package: int8 weights are packed for the
/// engine current at load time, and keep it (c10::QEngine numbering).
fn set_quant_engine(name: &str) -> Result<(), ModelError> {
    let id = match name {
        "fbgemm" => 1,
        "qnnpack" => 2,
        "onednn" => 3,
        "x86" => 4,
        other => return Err(ModelError::Package(format!("unknown quant_engine `{other}`"))),
    };
    // SAFETY: a plain C function taking an int; it catches every C++ exception itself.
    match unsafe { graspd_set_qengine(id) } {
        0 => Ok(()),
        1 => Err(ModelError::Package(format!("this libtorch has no `{name}` quantized engine"))),
        _ => Err(ModelError::Package(format!("libtorch refused the `{name}` quantized engine"))),
    }
}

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

impl TorchVcot {
    pub fn load(package: &Path, device: &str) -> Result<TorchVcot, ModelError> {
        let manifest = Manifest::load(package)?;
        let prompter = Prompter::load(&manifest.file(package, "tokenizer")?, &manifest)?;
        let device = parse_device(device)?;
        // The profiling executor makes the first calls take seconds for no
        // steady-state gain on these graphs (measured: docs/benchmarks.md).
        tch::jit::set_graph_executor_optimize(false);
        // The engine is process-wide: a package loading on another thread must not switch it
        // between this one's selection and its weights being packed.
        static LOADING: std::sync::Mutex<()> = std::sync::Mutex::new(());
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
            Ok(m)
        };
        let model = TorchVcot {
            decode_rule: DecodeRule::Strict,
            action_dtype: ActionDtype::from_manifest(&manifest.dtype)?,
            encode_images: load("encode_images")?,
            embed_tokens: load("embed_tokens")?,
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
            .embed_tokens
            .forward_ts(&[Tensor::from_slice(&[m.token_ids.bos, last]).view([1, 2]).to_device(self.device)])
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

    /// SigLIP features of the given images, `[n·image_tokens, D]`.
    fn encode(&self, images: &[&RgbImage]) -> Result<Tensor, ModelError> {
        let s = self.manifest.image_size;
        let mut px = Vec::with_capacity(images.len() * 3 * (s * s) as usize);
        for img in images {
            px.extend(preprocess::siglip_pixels(img, s, self.manifest.image_mean, self.manifest.image_std));
        }
        let x = Tensor::from_slice(&px).view([images.len() as i64, 3, s as i64, s as i64]).to_device(self.device);
        let f = self.encode_images.forward_ts(&[x]).map_err(torch_err)?;
        let expect = [images.len() as i64, self.manifest.image_tokens as i64, self.manifest.hidden_size as i64];
        if f.size() != expect {
            return Err(ModelError::BadOutput(format!("encode_images gave {:?}, expected {expect:?}", f.size())));
        }
        Ok(f.view([-1, self.manifest.hidden_size as i64]))
    }

    /// Token embeddings with the `<image>` rows replaced by image features, in order.
    fn embed(&self, ids: &[i64], features: Option<&Tensor>) -> Result<Tensor, ModelError> {
        let t = Tensor::from_slice(ids).view([1, -1]).to_device(self.device);
        let mut e = self.embed_tokens.forward_ts(&[t]).map_err(torch_err)?;
        let image_pos: Vec<i64> = ids
            .iter()
            .enumerate()
            .filter(|(_, &id)| id == self.manifest.token_ids.image)
            .map(|(i, _)| i as i64)
            .collect();
        if let Some(f) = features {
            if f.size()[0] != image_pos.len() as i64 {
                return Err(ModelError::BadInput(format!(
                    "{} image features for {} <image> tokens",
                    f.size()[0],
                    image_pos.len()
                )));
            }
            let index = Tensor::from_slice(&image_pos).to_device(self.device);
            e = e.index_copy(1, &index, &f.unsqueeze(0));
        }
        Ok(e)
    }

    /// Additive attention bias for a prompt of `t` tokens, or None where every query sees every
    /// key (a prefix-bidirectional prompt): the package's `*_visible` methods then run without
    /// one. A single decode step always sees its whole past.
    fn prompt_bias(&self, t: i64) -> Option<Tensor> {
        match self.manifest.mask {
            MaskConvention::PrefixBidirectional => None,
            // Query i may not see keys after itself.
            MaskConvention::Causal => {
                let blocked = Tensor::ones([t, t], (Kind::Float, self.device)).triu(1) * BLOCKED;
                Some(blocked.view([1, 1, t, t]))
            }
        }
    }

    fn positions(&self, from: i64, n: i64) -> Tensor {
        Tensor::arange_start(from, from + n, (Kind::Int64, self.device)).view([1, n])
    }

    /// One decoder call through `next_token`: the greedy token comes back as an id (the package
    /// screens the fp32 head exactly), so no 257216-float logits vector crosses the boundary.
    fn decoder_step(
        &self,
        embeds: Tensor,
        pos: Tensor,
        bias: Option<Tensor>,
        k: Tensor,
        v: Tensor,
    ) -> Result<(i64, Tensor, Tensor), ModelError> {
        let t = Instant::now();
        let out = match bias {
            Some(bias) => self.decoder.method_is("next_token", &[embeds, pos, bias, k, v].map(IValue::Tensor)),
            None => self.decoder.method_is("next_token_visible", &[embeds, pos, k, v].map(IValue::Tensor)),
        }
        .map_err(torch_err)?;
        let IValue::Tuple(mut parts) = out else {
            return Err(ModelError::BadOutput("decoder.next_token did not return a tuple".into()));
        };
        if parts.len() != 3 {
            return Err(ModelError::BadOutput(format!(
                "decoder.next_token returned {} values, expected 3",
                parts.len()
            )));
        }
        let (Some(IValue::Tensor(v)), Some(IValue::Tensor(k)), Some(IValue::Tensor(tok))) =
            (parts.pop(), parts.pop(), parts.pop())
        else {
            return Err(ModelError::BadOutput("decoder.next_token returned non-tensors".into()));
        };
        if tok.size() != [2] {
            return Err(ModelError::BadOutput(format!(
                "decoder.next_token gave a token tensor of shape {:?}",
                tok.size()
            )));
        }
        let next = tok.int64_value(&[0]);
        log::trace!("next token {next} ({} candidate head rows, {:.2?})", tok.int64_value(&[1]), t.elapsed());
        if next < 0 || next >= self.manifest.vocab_size as i64 {
            return Err(ModelError::BadOutput(if next == -1 {
                "the decoder produced non-finite values (NaN or infinity)".to_string()
            } else {
                format!("decoder.next_token gave token {next}, outside the vocabulary")
            }));
        }
        Ok((next, k, v))
    }

    /// Greedy decoding of up to `n` tokens with a KV cache (HF `generate` with
    /// `do_sample=False`): stops early at `<eos>`, which is kept in the result.
    fn greedy(&self, ids: &[i64], features: &Tensor, n: usize) -> Result<Vec<i64>, ModelError> {
        let m = &self.manifest;
        let l = ids.len() as i64;
        let empty = Tensor::zeros(
            [m.num_layers as i64, 1, m.num_kv_heads as i64, 0, m.head_dim as i64],
            (Kind::Float, self.device),
        );
        let embeds = self.embed(ids, Some(features))?;
        let (mut tok, mut k, mut v) =
            self.decoder_step(embeds, self.positions(1, l), self.prompt_bias(l), empty.shallow_clone(), empty)?;
        let mut out = vec![tok];
        while out.len() < n && tok != m.token_ids.eos {
            let e = self.embed(&[tok], None)?;
            // PaliGemma positions are 1-based: the first fed-back token is at L + 1.
            let pos = self.positions(l + out.len() as i64, 1);
            (tok, k, v) = self.decoder_step(e, pos, None, k, v)?;
            out.push(tok);
        }
        Ok(out)
    }

    fn mlp_actions(&self, ids: &[i64], features: &Tensor) -> Result<Vec<f32>, ModelError> {
        let l = ids.len() as i64;
        let action_pos: Vec<i64> = ids
            .iter()
            .enumerate()
            .filter(|(_, &id)| id == self.manifest.token_ids.action)
            .map(|(i, _)| i as i64)
            .collect();
        let embeds = self.embed(ids, Some(features))?;
        let index = Tensor::from_slice(&action_pos).to_device(self.device);
        let pos = self.positions(1, l);
        let out = match self.prompt_bias(l) {
            Some(bias) => self.decoder.method_is("grasp", &[embeds, pos, bias, index].map(IValue::Tensor)),
            None => self.decoder.method_is("grasp_visible", &[embeds, pos, index].map(IValue::Tensor)),
        };
        let a = match out.map_err(|e| {
            ModelError::Package(format!("decoder.pt has no usable `grasp`/`grasp_visible` method (MLP head): {e}"))
        })? {
            IValue::Tensor(t) => t,
            other => return Err(ModelError::BadOutput(format!("decoder.grasp returned {other:?}"))),
        };
        let a = a.to_device(Device::Cpu).to_kind(Kind::Float).flatten(0, -1);
        Vec::<f32>::try_from(&a).map_err(torch_err)
    }
}

impl GraspModel for TorchVcot {
    fn working_size(&self) -> u32 {
        self.manifest.working_size
    }

    fn head(&self) -> Head {
        self.manifest.head
    }

    fn set_decode_rule(&mut self, rule: DecodeRule) {
        self.decode_rule = rule;
    }

    fn strict_reads(&self, out: &QueryOutput) -> bool {
        let t = &self.manifest.token_ids;
        let grasp0 = t.grasp0.unwrap_or(t.loc0);
        decode::strict_reads(&out.detect_ids, t.loc0, t.loc_count)
            && decode::strict_reads(&out.grasp_ids, grasp0, t.loc_count)
    }

    fn query(&mut self, working: &RgbImage, object: &str) -> Result<QueryOutput, ModelError> {
        let _guard = tch::no_grad_guard();
        let t0 = Instant::now();
        let object = prompt::check_object(object)?;
        let size = self.manifest.working_size;
        if working.dimensions() != (size, size) {
            return Err(ModelError::BadInput(format!(
                "working image is {:?}, expected {size}x{size}",
                working.dimensions()
            )));
        }
        let mut timings = QueryTimings::default();
        let ids1 = self.prompter.detect(object)?;
        let ids2 = self.prompter.grasp(object)?;
        timings.preprocess = t0.elapsed();

        let t = Instant::now();
        let feat_w = self.encode(&[working])?;
        timings.encode_image = t.elapsed();

        let t = Instant::now();
        let detect_ids = self.greedy(&ids1, &feat_w, 4)?;
        timings.detect = t.elapsed();
        let tok = &self.manifest.token_ids;
        let bbox: PixelBox = match self.decode_rule {
            DecodeRule::Strict => decode::decode_box(&detect_ids, tok, size)?,
            DecodeRule::Official => decode::decode_box_official(&self.prompter.decode(&detect_ids)?, tok, size)?,
        };
        let crop = decode::crop_region(bbox, size as i64, size as i64);

        let t = Instant::now();
        let crop_img = image::imageops::crop_imm(
            working,
            crop.left as u32,
            crop.top as u32,
            (crop.right - crop.left) as u32,
            (crop.bottom - crop.top) as u32,
        )
        .to_image();
        let feat_c = self.encode(&[&crop_img])?;
        let features = Tensor::cat(&[feat_w, feat_c], 0);
        timings.encode_crop = t.elapsed();

        let t = Instant::now();
        let (actions, grasp_ids, grasp) = match self.manifest.head {
            Head::Mlp => {
                let a = self.mlp_actions(&ids2, &features)?;
                let g = decode::decode_mlp(&a, size, self.manifest.angle_bins, self.action_dtype)?;
                (a, Vec::new(), g)
            }
            Head::Lm => {
                let ids = self.greedy(&ids2, &features, 5)?;
                let g = match self.decode_rule {
                    DecodeRule::Strict => decode::decode_lm(&ids, tok, size)?,
                    DecodeRule::Official => decode::decode_lm_official(&self.prompter.decode(&ids)?, tok, size)?,
                };
                (Vec::new(), ids, g)
            }
        };
        timings.grasp = t.elapsed();
        timings.total = t0.elapsed();
        Ok(QueryOutput { object: object.to_string(), detect_ids, bbox, crop, actions, grasp_ids, grasp, timings })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    extern "C" {
        fn graspd_gelu_tanh_f32(input: *const f32, output: *mut f32, n: usize);
        fn graspd_rms_norm_row_f32(x: *const f32, w: *const f32, out: *mut f32, d: usize, eps: f32);
        fn graspd_rms_norm_op_f32(x: *const f32, rows: i64, d: i64, w: *const f32, out: *mut f32, eps: f64);
        fn graspd_rope_op_f32(
            x: *const f32,
            b: i64,
            h: i64,
            t: i64,
            d: i64,
            cos: *const f32,
            sin: *const f32,
            out: *mut f32,
        );
    }

    /// graspd::rms_norm called through libtorch's dispatcher, as a package calls it.
    fn call_rms_norm(x: &Tensor, w: &Tensor, eps: f64) -> Tensor {
        let d = w.size1().unwrap();
        let xs = Vec::<f32>::try_from(x.contiguous().view([-1])).unwrap();
        let ws = Vec::<f32>::try_from(w).unwrap();
        let mut y = vec![0f32; xs.len()];
        // SAFETY: x and y hold rows * d floats, w holds d.
        unsafe { graspd_rms_norm_op_f32(xs.as_ptr(), xs.len() as i64 / d, d, ws.as_ptr(), y.as_mut_ptr(), eps) };
        Tensor::from_slice(&y).view(x.size().as_slice())
    }

    fn fast_gelu(x: &[f32]) -> Vec<f32> {
        let mut y = vec![0f32; x.len()];
        // SAFETY: both buffers hold x.len() floats.
        unsafe { graspd_gelu_tanh_f32(x.as_ptr(), y.as_mut_ptr(), x.len()) };
        y
    }

    fn exact_gelu(x: f32) -> f64 {
        let x = x as f64;
        0.5 * x * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x)).tanh())
    }

    /// graspd::gelu_tanh against an f64 evaluation and against ATen's own kernel, on a dense
    /// grid over [-20, 20] (an odd length, so the vector loop's tail runs too).
    #[test]
    fn gelu_kernel_matches_aten_and_f64() {
        let x: Vec<f32> = (0..400_001).map(|i| -20.0 + i as f32 * 1e-4).collect();
        let ours = fast_gelu(&x);
        let aten = Vec::<f32>::try_from(Tensor::from_slice(&x).gelu("tanh")).unwrap();
        let (mut err_ours, mut err_aten, mut diff) = (0f64, 0f64, 0f32);
        for i in 0..x.len() {
            let want = exact_gelu(x[i]);
            err_ours = err_ours.max((ours[i] as f64 - want).abs());
            err_aten = err_aten.max((aten[i] as f64 - want).abs());
            diff = diff.max((ours[i] - aten[i]).abs());
        }
        assert!(err_ours < 6e-7, "max abs error against f64 {err_ours:e} (ATen's: {err_aten:e})");
        assert!(diff < 1e-6, "max abs difference to ATen {diff:e}");
        // Far tails: x itself, and an exact zero (ATen's 0.5 x (1 + tanh) gives -0 there too).
        let tails = fast_gelu(&[30.0, 1e30, -30.0, -1e30, f32::MAX, 0.0]);
        assert_eq!(tails, [30.0, 1e30, -0.0, -0.0, f32::MAX, 0.0]);
        assert!(tails[2].is_sign_negative());
        let bad = fast_gelu(&[f32::NAN, f32::NEG_INFINITY, f32::INFINITY]);
        assert!(bad[0].is_nan() && bad[1].is_nan() && bad[2] == f32::INFINITY, "{bad:?}");
    }

    /// HF's Gemma2RMSNorm op for op in ATen: what graspd::rms_norm's CPU kernel replaces.
    fn aten_rms_norm(x: &Tensor, w: &Tensor, eps: f64) -> Tensor {
        x * (x.pow_tensor_scalar(2).mean_dim(-1, true, Kind::Float) + eps).rsqrt() * (w + 1.0)
    }

    /// graspd::rms_norm against HF's form in ATen and an f64 evaluation, at the widths the
    /// packages use (tiny 64, small 128, the 3B model's 2304) and at ones off the 16-lane
    /// loop (tails), through the registered op (rows in parallel) and the bare row kernel.
    #[test]
    fn rms_norm_kernel_matches_aten_and_f64() {
        tch::manual_seed(5);
        for d in [1i64, 7, 16, 64, 100, 128, 2304] {
            let x = Tensor::randn([3, 37, d], (Kind::Float, Device::Cpu)) * 4.0;
            let w = Tensor::randn([d], (Kind::Float, Device::Cpu)) * 0.1;
            let want = aten_rms_norm(&x, &w, 1e-6);
            let op = call_rms_norm(&x, &w, 1e-6);
            let diff = f64::try_from((&op - &want).abs().max()).unwrap();
            let scale = f64::try_from(want.abs().max()).unwrap();
            assert!(diff <= 4.0 * f32::EPSILON as f64 * scale, "d={d}: max diff to ATen {diff:e} (|y| <= {scale})");
            // One row through the bare kernel against f64.
            let xs = Vec::<f32>::try_from(x.get(1).get(5)).unwrap();
            let ws = Vec::<f32>::try_from(&w).unwrap();
            let mut y = vec![0f32; xs.len()];
            // SAFETY: x, w and y hold d floats each.
            unsafe { graspd_rms_norm_row_f32(xs.as_ptr(), ws.as_ptr(), y.as_mut_ptr(), xs.len(), 1e-6) };
            let ms = xs.iter().map(|&v| (v as f64) * (v as f64)).sum::<f64>() / xs.len() as f64;
            for k in 0..xs.len() {
                let exact = xs[k] as f64 / (ms + 1e-6).sqrt() * (1.0 + ws[k] as f64);
                assert!((y[k] as f64 - exact).abs() <= 4e-7 * exact.abs().max(1.0), "d={d} k={k}: {} vs {exact}", y[k]);
            }
            assert_eq!(y, Vec::<f32>::try_from(op.get(1).get(5)).unwrap(), "d={d}: the op is the row kernel");
        }
        // A zero row is eps-guarded (x * 1/sqrt(eps) = 0); NaN propagates, as in ATen.
        let z = call_rms_norm(
            &Tensor::zeros([1, 8], (Kind::Float, Device::Cpu)),
            &Tensor::zeros([8], (Kind::Float, Device::Cpu)),
            1e-6,
        );
        assert_eq!(f64::try_from(z.abs().sum(Kind::Double)).unwrap(), 0.0);
        let n = Tensor::from_slice(&[1f32, f32::NAN, 2.0]).view([1, 3]);
        assert!(bool::try_from(call_rms_norm(&n, &Tensor::zeros([3], (Kind::Float, Device::Cpu)), 1e-6).isnan().all())
            .unwrap());
    }

    /// graspd::rope is HF's apply_rotary_pos_emb bit for bit (same multiplies and add per
    /// element) on the transposed projections the layers give it: decode steps (T = 1),
    /// prompts, one and several heads, the head dims of tiny (16), small (32) and the 3B (256).
    #[test]
    fn rope_kernel_is_atens_bit_for_bit() {
        tch::manual_seed(9);
        let f = (Kind::Float, Device::Cpu);
        for (h, t, d) in [(1i64, 1i64, 16i64), (4, 1, 32), (4, 37, 32), (2, 260, 16), (8, 5, 256)] {
            let x = Tensor::randn([1, t, h, d], f);
            let (cos, sin) = (Tensor::randn([1, t, d], f), Tensor::randn([1, t, d], f));
            // HF: q * cos + rotate_half(q) * sin, rotate_half(q) = cat(-q2, q1).
            let xt = x.transpose(1, 2);
            let rotated = Tensor::cat(&[-xt.narrow(-1, d / 2, d / 2), xt.narrow(-1, 0, d / 2)], -1);
            let want = &xt * cos.unsqueeze(1) + rotated * sin.unsqueeze(1);
            let xs = Vec::<f32>::try_from(x.view([-1])).unwrap();
            let (cs, ss) =
                (Vec::<f32>::try_from(cos.view([-1])).unwrap(), Vec::<f32>::try_from(sin.view([-1])).unwrap());
            let mut y = vec![0f32; xs.len()];
            // SAFETY: x and y hold h t d floats, cos and sin t d.
            unsafe { graspd_rope_op_f32(xs.as_ptr(), 1, h, t, d, cs.as_ptr(), ss.as_ptr(), y.as_mut_ptr()) };
            assert_eq!(y, Vec::<f32>::try_from(want.contiguous().view([-1])).unwrap(), "h={h} t={t} d={d}");
        }
    }

    /// The profiler sees the ops that ran, with their call counts, and nothing from before it.
    #[test]
    fn profile_counts_the_ops_that_ran() {
        let a = Tensor::randn([64, 64], (Kind::Float, Device::Cpu));
        let _ = a.matmul(&a); // before: not in the profile
        let (sum, ops) = profile(|| {
            let mut acc = a.shallow_clone();
            for _ in 0..3 {
                acc = acc.matmul(&a).tanh();
            }
            f64::try_from(acc.sum(Kind::Double)).unwrap()
        })
        .unwrap();
        assert!(sum.is_finite());
        let calls = |name: &str| ops.iter().find(|o| o.name == name).map(|o| o.calls);
        assert_eq!(calls("aten::matmul"), Some(3), "{ops:?}");
        assert_eq!(calls("aten::tanh"), Some(3), "{ops:?}");
        assert!(ops.iter().all(|o| o.calls > 0), "{ops:?}");
        assert!(ops.iter().any(|o| o.name == "aten::matmul" && o.total > std::time::Duration::ZERO), "{ops:?}");
    }

    /// libtorch's texts, as tch returns them: one line, no C++ frames, the re-raised error
    /// of a TorchScript failure.
    #[test]
    fn libtorch_messages_become_one_line() {
        let load = "Internal torch error:\n PytorchStreamReader failed reading zip archive: failed finding central directory\n\
                    Exception raised from valid at /pytorch/caffe2/serialize/inline_container.cc:236 (most recent call first):\n\
                    frame #0: c10::Error::Error(c10::SourceLocation, std::string) + 0x98 (0x7f in libc10.so)\n\
                    frame #1: c10::detail::torchCheckFail(char const*, char const*, unsigned int, std::string const&) + 0x6a";
        assert_eq!(
            libtorch_message(load),
            "PytorchStreamReader failed reading zip archive: failed finding central directory"
        );
        let script = "The following operation failed in the TorchScript interpreter.\nTraceback of TorchScript, serialized code (most recent call last):\n  \
                      File \"code/__torch__/export.py\", line 40, in next_token_visible\n    _0 = torch.cat([k, k1], -2)\n         ~~~~~~~~~ <--- HERE\n\
                      RuntimeError: Sizes of tensors must match except in dimension 2. Expected size 2 but got size 1 for tensor number 1 in the list.\n";
        assert_eq!(
            libtorch_message(script),
            "Sizes of tensors must match except in dimension 2. Expected size 2 but got size 1 for tensor number 1 in the list."
        );
        assert_eq!(libtorch_message("  \n"), "libtorch gave no message");
        assert!(libtorch_message(&"x".repeat(5000)).chars().count() <= 401);
    }

    #[test]
    fn custom_ops_are_registered_and_unknown_ones_refused() {
        let mut m: Manifest = serde_json::from_value(serde_json::json!({
            "format_version": crate::model::manifest::FORMAT_VERSION, "head": "mlp", "hidden_size": 8,
            "vocab_size": 2000, "num_layers": 1, "num_kv_heads": 1, "head_dim": 8, "image_tokens": 4,
            "image_size": 224, "working_size": 416, "num_action_tokens": 22, "angle_bins": 18,
            "token_ids": {"pad": 0, "eos": 1, "bos": 2, "newline": 3, "image": 4, "action": 5, "loc0": 10, "loc_count": 1024},
            "mask": "prefix_bidirectional", "attn_softcap": null, "final_softcap": null, "dtype": "fp32",
            "quantization": null, "image_mean": [0.5, 0.5, 0.5], "image_std": [0.5, 0.5, 0.5],
            "custom_ops": ["graspd::gelu_tanh", "graspd::rms_norm", "graspd::rope"],
            "files": {"encode_images": "e.pt", "embed_tokens": "t.pt", "decoder": "d.pt", "tokenizer": "t.json"}
        }))
        .unwrap();
        check_custom_ops(&m).unwrap();
        m.custom_ops.push("graspd::no_such_op".into());
        let e = check_custom_ops(&m).unwrap_err().to_string();
        assert!(e.contains("`graspd::no_such_op`") && e.contains("re-export"), "{e}");
    }
}
