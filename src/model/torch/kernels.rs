//! graspd's own operators (src/model/kernels.cpp): whether an operator a package calls is
//! registered, the switch between graspd's kernels and ATen's, and the per-op counters.

use crate::model::{Manifest, ModelError};

extern "C" {
    /// src/model/kernels.cpp: 1 when the operator ("graspd::rms_norm") is registered (it registers
    /// graspd's operators first: they are not registered at start-up, so that a binary which
    /// loads no model does not start libtorch).
    fn graspd_has_op(name: *const std::ffi::c_char) -> i32;
    fn graspd_use_fast_kernels(on: i32);
    fn graspd_fast_kernel_calls(name: *const std::ffi::c_char) -> i64;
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
pub(super) fn check_custom_ops(manifest: &Manifest) -> Result<(), ModelError> {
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

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind, Tensor};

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
