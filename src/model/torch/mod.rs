//! The VCoT query on libtorch: TorchScript pieces from the model package, with
//! the prompt assembly, embedding merge, masks and greedy KV-cache loop here.
//!
//! The runtime:
//! - `load`: [`TorchVcot::load`]: the device, the quantized engine, the package's three
//!   modules, and the probe that checks the manifest against them;
//! - `infer`: the steps of a query on tensors: image features, embeddings with the image
//!   rows merged in, the attention bias, one decoder step, greedy decoding, the MLP head;
//! - `query`: [`TorchVcot`] as a [`GraspModel`]: the two turns of a VCoT query, decoded.
//!
//! Beside it, the FFI to graspd's own C++ (src/model/*.cpp) and to libtorch's texts:
//! - `kernels`: graspd's operators (kernels.cpp): registered ops, the fast-kernel switch
//!   and counters;
//! - `qengine`: selecting libtorch's quantized engine (qengine.cpp);
//! - `packed`: freeing the int8 originals oneDNN's packed weights keep (packed.cpp);
//! - `profiler`: libtorch's CPU profiler (profiler.cpp), [`profile`];
//! - `message`: libtorch's error texts as one line.

mod infer;
mod kernels;
mod load;
mod message;
mod packed;
mod profiler;
mod qengine;
mod query;

use tch::{CModule, Device};

use super::decode::{ActionDtype, DecodeRule};
use super::prompt::Prompter;
#[cfg(doc)]
use super::GraspModel;
use super::Manifest;

pub use kernels::{fast_kernel_calls, use_fast_kernels};
pub use profiler::{profile, OpTime};

pub struct TorchVcot {
    manifest: Manifest,
    prompter: Prompter,
    device: Device,
    encode_images: CModule,
    embed_tokens: CModule,
    /// int8 packages: the embedding's int8 rows, mapped from `embed_rows` (embed_tokens' second
    /// input); pages become resident as prompts read their rows.
    embed_rows: Option<tch::Tensor>,
    /// `forward`: prefill / cached step; MLP packages add a `grasp` method (turn 2
    /// with the action head) over the same weights.
    decoder: CModule,
    decode_rule: DecodeRule,
    /// [`GraspModel::set_bench_fallback_box`]; `None` outside benchmarks.
    bench_fallback_box: Option<super::decode::PixelBox>,
    /// The package's dtype: the official decoding multiplies the actions in it.
    action_dtype: ActionDtype,
}
