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
//
// graspd::rms_norm: Gemma's RMSNorm, x / sqrt(mean(x^2) + eps) * (1 + w) over the last dim, in
// float, as transformers' Gemma2RMSNorm computes it. TorchScript runs HF's form as 7 ATen ops
// (pow, mean, add, rsqrt, mul, add, mul), each a pass and an allocation: 56 us for one 128-wide
// row here, 150 for 539. One pass per row instead; only the order of the mean's sum differs.
//
// graspd::rope: the rotary position embedding of one query or key tensor, (x * cos) +
// (rotate_half(x) * sin), HF's apply_rotary_pos_emb. As ATen ops that is 8 (two slices, neg,
// cat, two muls, add, plus the unsqueezes) per tensor per layer; here one pass with the same
// multiplies and add per element, so the result is ATen's bit for bit.
#include <atomic>
#include <cmath>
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

// Calls that ran graspd's own kernel, per op: tests/model_kernels.rs checks that a package's
// query reaches each of them (one relaxed increment per call).
std::atomic<uint64_t> gelu_fast_calls{0};
std::atomic<uint64_t> rms_norm_fast_calls{0};
std::atomic<uint64_t> rope_fast_calls{0};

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
  gelu_fast_calls.fetch_add(1, std::memory_order_relaxed);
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

// One row of the RMSNorm. The sum of squares runs in 16 fixed lanes, folded pairwise: GCC
// vectorizes it without reassociating, so every ISA clone sums in the same order. x * x and
// 1 / sqrt are ATen's pow(2) and rsqrt exactly.
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
__attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#endif
void rms_norm_row(const float* __restrict x, const float* __restrict w, float* __restrict out, std::size_t d,
                  float eps) {
  constexpr std::size_t kLanes = 16;
  float acc[kLanes] = {};
  std::size_t i = 0;
  for (; i + kLanes <= d; i += kLanes) {
    for (std::size_t j = 0; j < kLanes; ++j) acc[j] += x[i + j] * x[i + j];
  }
  for (std::size_t j = 0; i < d; ++i, ++j) acc[j] += x[i] * x[i];
  for (std::size_t width = kLanes / 2; width > 0; width /= 2) {
    for (std::size_t j = 0; j < width; ++j) acc[j] += acc[j + width];
  }
  const float r = 1.0f / std::sqrt(acc[0] / static_cast<float>(d) + eps);
  for (std::size_t k = 0; k < d; ++k) out[k] = (x[k] * r) * (1.0f + w[k]);
}

// HF's Gemma2RMSNorm.forward op for op (models/vcot_common.py registers the same for Python).
at::Tensor rms_norm_aten(const at::Tensor& x, const at::Tensor& weight, double eps) {
  at::Tensor xf = x.to(at::kFloat);
  at::Tensor out = xf * at::rsqrt(xf.pow(2).mean(-1, /*keepdim=*/true) + eps);
  return (out * (weight.to(at::kFloat) + 1.0)).to(x.scalar_type());
}

at::Tensor rms_norm_cpu(const at::Tensor& x, const at::Tensor& weight, double eps) {
  TORCH_CHECK(x.dim() >= 1 && weight.dim() == 1 && x.size(-1) == weight.size(0),
              "graspd::rms_norm: weight ", weight.sizes(), " does not match the last dim of ", x.sizes());
  if (x.scalar_type() != at::kFloat || weight.scalar_type() != at::kFloat ||
      !use_fast.load(std::memory_order_relaxed)) {
    return rms_norm_aten(x, weight, eps);  // bf16 packages: ATen's
  }
  rms_norm_fast_calls.fetch_add(1, std::memory_order_relaxed);
  at::Tensor in = x.contiguous();
  at::Tensor w = weight.contiguous();
  at::Tensor out = at::empty_like(in);
  const auto d = static_cast<std::size_t>(in.size(-1));
  const int64_t rows = d == 0 ? 0 : in.numel() / static_cast<int64_t>(d);
  const float* src = in.const_data_ptr<float>();
  const float* wp = w.const_data_ptr<float>();
  float* dst = out.mutable_data_ptr<float>();
  const auto e = static_cast<float>(eps);
  at::parallel_for(0, rows, 64, [&](int64_t begin, int64_t end) {
    for (int64_t row = begin; row < end; ++row) rms_norm_row(src + row * d, wp, dst + row * d, d, e);
  });
  return out;
}

// HF's form (export.py's _rope), op for op.
at::Tensor rope_aten(const at::Tensor& x, const at::Tensor& cos, const at::Tensor& sin) {
  const int64_t half = x.size(-1) / 2;
  at::Tensor c = cos.unsqueeze(1);
  at::Tensor s = sin.unsqueeze(1);
  at::Tensor rotated = at::cat({-x.slice(-1, half), x.slice(-1, 0, half)}, -1);
  return (x * c) + (rotated * s);
}

// x [B, H, T, D] with unit stride along D (a transposed projection, as the layers give it);
// cos, sin [B, T, D]. One (b, h, t) row: out = x * cos + rotate_half(x) * sin.
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
__attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#endif
void rope_row(const float* __restrict x, const float* __restrict c, const float* __restrict s, float* __restrict out,
              std::size_t d) {
  const std::size_t half = d / 2;
  for (std::size_t i = 0; i < half; ++i) out[i] = (x[i] * c[i]) + (-x[i + half] * s[i]);
  for (std::size_t i = half; i < d; ++i) out[i] = (x[i] * c[i]) + (x[i - half] * s[i]);
}

at::Tensor rope_cpu(const at::Tensor& x, const at::Tensor& cos, const at::Tensor& sin) {
  const bool fits = x.dim() == 4 && cos.dim() == 3 && sin.sizes() == cos.sizes() && x.size(0) == cos.size(0) &&
                    x.size(2) == cos.size(1) && x.size(3) == cos.size(2) && x.size(3) % 2 == 0 && x.stride(3) == 1;
  if (!fits || x.scalar_type() != at::kFloat || cos.scalar_type() != at::kFloat ||
      sin.scalar_type() != at::kFloat || !use_fast.load(std::memory_order_relaxed)) {
    return rope_aten(x, cos, sin);  // other layouts and dtypes: ATen's
  }
  rope_fast_calls.fetch_add(1, std::memory_order_relaxed);
  at::Tensor c = cos.contiguous();
  at::Tensor s = sin.contiguous();
  // ATen's elementwise ops give a transposed input's layout to their output; so does this.
  at::Tensor out = at::empty_like(x);
  const int64_t B = x.size(0), H = x.size(1), T = x.size(2), D = x.size(3);
  const float* xp = x.const_data_ptr<float>();
  const float* cp = c.const_data_ptr<float>();
  const float* sp = s.const_data_ptr<float>();
  float* op = out.mutable_data_ptr<float>();
  at::parallel_for(0, B * H * T, 256, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / (H * T), h = (r / T) % H, t = r % T;
      const int64_t cs = (b * T + t) * D;
      rope_row(xp + b * x.stride(0) + h * x.stride(1) + t * x.stride(2), cp + cs, sp + cs,
               op + b * out.stride(0) + h * out.stride(1) + t * out.stride(2), static_cast<std::size_t>(D));
    }
  });
  return out;
}

}  // namespace

// The operators are registered on first use (graspd_register_ops, which graspd_has_op calls:
// TorchVcot::load asks it for each operator a package uses), not by TORCH_LIBRARY's static
// initialisers: a static initialiser is a root the linker keeps, so it made every binary that
// links the library load libtorch at start-up, and `graspd grasp stop` must start in
// milliseconds. Function-local statics: registered once, thread-safe, kept for the process.
static void graspd_register_ops() {
  static torch::Library def(torch::Library::DEF, "graspd", std::nullopt, __FILE__, __LINE__);
  static torch::Library aten(torch::Library::IMPL, "graspd", c10::DispatchKey::CompositeExplicitAutograd,
                             __FILE__, __LINE__);
  static torch::Library cpu(torch::Library::IMPL, "graspd", c10::DispatchKey::CPU, __FILE__, __LINE__);
  static const bool registered = [] {
    def.def("gelu_tanh(Tensor self) -> Tensor");
    def.def("rms_norm(Tensor self, Tensor weight, float eps) -> Tensor");
    def.def("rope(Tensor self, Tensor cos, Tensor sin) -> Tensor");
    // Every other device (CUDA): ATen's kernels.
    aten.impl("gelu_tanh", gelu_tanh_aten);
    aten.impl("rms_norm", rms_norm_aten);
    aten.impl("rope", rope_aten);
    cpu.impl("gelu_tanh", gelu_tanh_cpu);
    cpu.impl("rms_norm", rms_norm_cpu);
    cpu.impl("rope", rope_cpu);
    return true;
  }();
  (void)registered;
}

// 1 when an operator of this name ("graspd::gelu_tanh") is registered in this process.
extern "C" int graspd_has_op(const char* name) {
  try {
    graspd_register_ops();
    return c10::Dispatcher::singleton().findSchema({name, ""}).has_value() ? 1 : 0;
  } catch (...) {
    return 0;
  }
}

extern "C" void graspd_use_fast_kernels(int on) { use_fast.store(on != 0); }

// How many calls of this op ran graspd's kernel so far; -1 for a name that has none.
extern "C" int64_t graspd_fast_kernel_calls(const char* name) {
  if (std::strcmp(name, "graspd::gelu_tanh") == 0) return static_cast<int64_t>(gelu_fast_calls.load());
  if (std::strcmp(name, "graspd::rms_norm") == 0) return static_cast<int64_t>(rms_norm_fast_calls.load());
  if (std::strcmp(name, "graspd::rope") == 0) return static_cast<int64_t>(rope_fast_calls.load());
  return -1;
}

// The CPU kernels on plain buffers, for the tests.
extern "C" void graspd_gelu_tanh_f32(const float* in, float* out, std::size_t n) { gelu_tanh_span(in, out, n); }
// graspd::rms_norm through the dispatcher (the registration and the row loop), on plain buffers.
extern "C" void graspd_rms_norm_op_f32(const float* x, int64_t rows, int64_t d, const float* w, float* out,
                                       double eps) {
  const auto opts = at::TensorOptions().dtype(at::kFloat);
  at::Tensor xt = at::from_blob(const_cast<float*>(x), {rows, d}, opts);
  at::Tensor wt = at::from_blob(const_cast<float*>(w), {d}, opts);
  graspd_register_ops();
  static const auto op = c10::Dispatcher::singleton()
                             .findSchemaOrThrow("graspd::rms_norm", "")
                             .typed<at::Tensor(const at::Tensor&, const at::Tensor&, double)>();
  at::Tensor y = op.call(xt, wt, eps);
  std::memcpy(out, y.const_data_ptr<float>(), sizeof(float) * static_cast<std::size_t>(rows * d));
}
// graspd::rope through the dispatcher on x laid out [B, T, H, D] (a projection's output), viewed
// as [B, H, T, D] as the layers call it; cos, sin [B, T, D]; out [B, H, T, D] contiguous.
extern "C" void graspd_rope_op_f32(const float* x, int64_t b, int64_t h, int64_t t, int64_t d, const float* cos,
                                   const float* sin, float* out) {
  const auto opts = at::TensorOptions().dtype(at::kFloat);
  at::Tensor xt = at::from_blob(const_cast<float*>(x), {b, t, h, d}, opts).transpose(1, 2);
  at::Tensor ct = at::from_blob(const_cast<float*>(cos), {b, t, d}, opts);
  at::Tensor st = at::from_blob(const_cast<float*>(sin), {b, t, d}, opts);
  graspd_register_ops();
  static const auto op =
      c10::Dispatcher::singleton()
          .findSchemaOrThrow("graspd::rope", "")
          .typed<at::Tensor(const at::Tensor&, const at::Tensor&, const at::Tensor&)>();
  at::Tensor y = op.call(xt, ct, st).contiguous();
  std::memcpy(out, y.const_data_ptr<float>(), sizeof(float) * static_cast<std::size_t>(b * h * t * d));
}
extern "C" void graspd_rms_norm_row_f32(const float* x, const float* w, float* out, std::size_t d, float eps) {
  rms_norm_row(x, w, out, d, eps);
}
