//! Freeing what a loaded int8 package holds twice (src/model/packed.cpp): oneDNN's packed Linear
//! weights keep the int8 tensor they were packed from, which only saving the module again reads.

use tch::CModule;

use crate::model::ModelError;

extern "C" {
    /// src/model/packed.cpp: bytes freed (0 unless the engine is oneDNN), -1 when libtorch threw.
    fn graspd_release_packed_originals(module: *mut std::ffi::c_void) -> i64;
}

// tch keeps the module's `torch::jit::Module*` as CModule's one field and does not expose it.
// A struct of one pointer-sized field is that field; this fails to compile if tch adds another.
const _: () = assert!(std::mem::size_of::<CModule>() == std::mem::size_of::<*mut std::ffi::c_void>());

/// Frees the int8 originals of `module`'s oneDNN-packed Linear weights, and the heap pages the
/// load left free; returns the bytes freed. Call it once, after loading, before any query: the
/// module must never be saved afterwards (graspd never saves a package it loaded).
pub(super) fn release_packed_originals(module: &mut CModule) -> Result<u64, ModelError> {
    // SAFETY: see the size assertion above: the module's first (only) word is the pointer that
    // tch allocated and owns. `&mut` keeps any other user of the module out while it runs.
    let ptr = unsafe { *(module as *mut CModule as *mut *mut std::ffi::c_void) };
    // SAFETY: a live torch::jit::Module; the function catches every C++ exception.
    match unsafe { graspd_release_packed_originals(ptr) } {
        n if n >= 0 => Ok(n as u64),
        _ => Err(ModelError::Package("cannot release the int8 weights' packing originals (libtorch threw)".into())),
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use tch::{CModule, IValue, Kind, Tensor};

    use super::*;
    use crate::model::torch::kernels::check_custom_ops;
    use crate::model::torch::qengine::set_quant_engine;
    use crate::model::Manifest;

    /// One prefill of the tiny int8 package's decoder: its greedy token and KV cache.
    fn prefill(decoder: &CModule, m: &Manifest) -> Vec<Tensor> {
        let _guard = tch::no_grad_guard();
        let (t, d) = (5, m.hidden_size as i64);
        let embeds = (Tensor::arange(t * d, tch::kind::FLOAT_CPU).view([1, t, d]) * 0.37).sin();
        let pos = Tensor::arange_start(1, t + 1, (Kind::Int64, tch::Device::Cpu)).view([1, t]);
        let past =
            Tensor::zeros([m.num_layers as i64, 1, m.num_kv_heads as i64, 0, m.head_dim as i64], tch::kind::FLOAT_CPU);
        let inputs = [embeds, pos, past.shallow_clone(), past].map(IValue::Tensor);
        match decoder.method_is("next_token_visible", &inputs).unwrap() {
            IValue::Tuple(v) => v.into_iter().map(|x| Tensor::try_from(x).unwrap()).collect(),
            other => panic!("next_token_visible gave {other:?}"),
        }
    }

    #[test]
    fn onednn_originals_are_freed_and_the_outputs_stay_the_same() {
        let pkg = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/fixtures/packages/tiny-mlp-int8");
        let m = Manifest::load(&pkg).unwrap();
        check_custom_ops(&m).unwrap();
        let engine = m.quant_engine.clone().unwrap();
        // Both engines where this libtorch and CPU have oneDNN's int8 (the package's own), x86 always.
        let _loading = crate::model::torch::load::LOADING.lock().unwrap_or_else(|p| p.into_inner());
        for engine in [engine.as_str(), "x86"] {
            set_quant_engine(engine).unwrap();
            let mut decoder = CModule::load(pkg.join("decoder.pt")).unwrap();
            let before = prefill(&decoder, &m);
            let freed = release_packed_originals(&mut decoder).unwrap();
            let after = prefill(&decoder, &m);
            for (a, b) in before.iter().zip(&after) {
                assert!(a.equal(b), "{engine}: the outputs changed when the originals were freed");
            }
            if engine == "onednn" {
                // Every int8 Linear's weight: at least hidden_size² bytes per decoder layer.
                let least = (m.num_layers * m.hidden_size * m.hidden_size) as u64;
                assert!(freed >= least, "{engine}: freed {freed} bytes, expected at least {least}");
            } else {
                assert_eq!(freed, 0, "{engine} keeps no original, so nothing is freed");
            }
        }
    }
}
