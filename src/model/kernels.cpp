// graspd's own libtorch operators, registered when the graspd binary starts. A model package
// names the ones it calls in its manifest (`custom_ops`); models/export.py defines the same
// schemas in Python with ATen's implementation, so exporting and Python-side checks need none
// of this file.
//
// graspd::gelu_tanh: the tanh-approximated GELU of SigLIP and Gemma2. ATen's CPU kernel for
// approximate="tanh" runs at ~4.5 ns per float here (the erf GELU at ~0.8): about 16 ms of a
// 190 ms query on the small benchmark model. This one is ~3.5x faster. It computes the same
// function as x * sigmoid(2z), z = sqrt(2/pi) (x + 0.044715 x^3), which is 0.5 x (1 + tanh z)
// without the cancellation of 1 + tanh z at negative x; max abs error 5.2e-7 over [-20, 20]
// against an f64 evaluation (ATen's: 4.3e-7), checked in src/model/torch.rs's tests.
#include <atomic>
#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <cstring>

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/library.h>

namespace {

// GRASPD_KERNELS=aten runs ATen's kernels instead (to rule these out when chasing a parity
// difference); the vcot bench switches it per run with graspd_use_fast_kernels.
std::atomic<bool> use_fast{[] {
  const char* v = std::getenv("GRASPD_KERNELS");
  return !(v && std::strcmp(v, "aten") == 0);
}()};

inline float gelu_tanh_one(float x) {
  const float k2b = 1.5957691216057308f;  // 2 sqrt(2/pi)
  const float k2bk = 1.5957691216057308f * 0.044715f;
  float t = -(x * (k2b + k2bk * (x * x)));  // -2z
  t = t < -87.0f ? -87.0f : (t > 88.0f ? 88.0f : t);
  // exp(t) = 2^n exp(r), |r| <= ln2/2, Cephes' expf (n C1 is exact, C1 + C2 = ln 2): ~1 ulp.
  // Plain multiplies and adds, no FMA, so every ISA clone below rounds the same way.
  float n = (t * 1.44269504088896341f + 12582912.0f) - 12582912.0f;  // round to nearest
  float r = (t - n * 0.693359375f) - n * -2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = (p * (r * r) + r) + 1.0f;
  int32_t bits = (static_cast<int32_t>(n) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof scale);
  // Past the clamp exp(-2z) overflows and the exact value underflows: x * 0 (-0; NaN for -inf,
  // as ATen gives).
  return t >= 88.0f ? x * 0.0f : x / (1.0f + p * scale);
}

// Branch-free, so GCC vectorizes it (64-byte vectors on AVX-512); one clone per ISA level,
// chosen when the binary loads.
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
__attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#endif
void gelu_tanh_span(const float* __restrict in, float* __restrict out, std::size_t n) {
  for (std::size_t i = 0; i < n; ++i) out[i] = gelu_tanh_one(in[i]);
}

at::Tensor gelu_tanh_aten(const at::Tensor& x) { return at::gelu(x, "tanh"); }

at::Tensor gelu_tanh_cpu(const at::Tensor& x) {
  if (x.scalar_type() != at::kFloat || !use_fast.load(std::memory_order_relaxed)) {
    return gelu_tanh_aten(x);  // bf16 packages: ATen's
  }
  at::Tensor in = x.contiguous();
  at::Tensor out = at::empty_like(in);
  const float* src = in.const_data_ptr<float>();
  float* dst = out.mutable_data_ptr<float>();
  // libtorch's intra-op threads, as ATen's own elementwise kernels use them.
  at::parallel_for(0, in.numel(), 32768, [&](int64_t begin, int64_t end) {
    gelu_tanh_span(src + begin, dst + begin, static_cast<std::size_t>(end - begin));
  });
  return out;
}

}  // namespace

TORCH_LIBRARY(graspd, m) { m.def("gelu_tanh(Tensor self) -> Tensor"); }
// Every other device (CUDA): ATen's kernel.
TORCH_LIBRARY_IMPL(graspd, CompositeExplicitAutograd, m) { m.impl("gelu_tanh", gelu_tanh_aten); }
TORCH_LIBRARY_IMPL(graspd, CPU, m) { m.impl("gelu_tanh", gelu_tanh_cpu); }

// 1 when an operator of this name ("graspd::gelu_tanh") is registered in this process.
// TorchVcot::load calls it for the manifest's custom_ops, which also keeps this object file,
// and with it the registrations above, in every binary that loads a package.
extern "C" int graspd_has_op(const char* name) {
  try {
    return c10::Dispatcher::singleton().findSchema({name, ""}).has_value() ? 1 : 0;
  } catch (...) {
    return 0;
  }
}

extern "C" void graspd_use_fast_kernels(int on) { use_fast.store(on != 0); }

// The CPU kernel on a plain buffer, for the tests.
extern "C" void graspd_gelu_tanh_f32(const float* in, float* out, std::size_t n) { gelu_tanh_span(in, out, n); }
