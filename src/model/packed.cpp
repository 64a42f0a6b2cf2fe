// Dropping the int8 originals that oneDNN's packed Linear weights keep.
//
// An int8 package's Linear layers load as `LinearPackedParamsBase` objects (graph constants
// of the frozen modules). oneDNN's (PackedLinearWeightsOnednn) holds two copies of each
// weight: the reordered int8 weight its kernels read, and the int8 tensor it was packed from
// (`orig_weight_`), kept only for unpack(), i.e. for saving the module again. graspd never
// saves a loaded package, so the second copy (2.8 GiB of the released 3B's 3.4 GiB) is freed
// here. oneDNN's unpack() returns that tensor itself (not a copy), which is how it is reached
// without naming its type (its header needs ideep.hpp, which the torch wheel does not ship).
// The bias stays: the kernel reads the original bias's memory. fbgemm (the x86 engine) keeps
// no original, so this runs for oneDNN only.
#include <cstdint>
#include <functional>
#include <unordered_set>

#include <ATen/Context.h>
#include <ATen/native/quantized/PackedParams.h>
#include <torch/csrc/jit/api/module.h>
#include <torch/csrc/jit/ir/constants.h>
#include <torch/csrc/jit/ir/ir.h>

#ifdef __GLIBC__
#include <malloc.h>
#endif

namespace {

constexpr const char* kPacked = "__torch__.torch.classes.quantized.LinearPackedParamsBase";

bool is_packed_linear(const c10::IValue& v) {
  if (!v.isObject()) return false;
  auto cls = v.toObjectRef().type();
  return cls && cls->name() && cls->name()->qualifiedName() == kPacked;
}

// Frees one packed weight's original; its storage is counted once however many methods share it.
void release(const c10::IValue& v, std::unordered_set<c10::StorageImpl*>& seen, int64_t& freed) {
  auto packed = v.toCustomClass<LinearPackedParamsBase>();
  at::Tensor w = std::get<0>(packed->unpack());
  if (!w.has_storage()) return;
  c10::StorageImpl* impl = w.storage().unsafeGetStorageImpl();
  if (!seen.insert(impl).second) return;
  freed += static_cast<int64_t>(impl->nbytes());
  impl->reset();
}

void walk(torch::jit::Block* block, std::unordered_set<c10::StorageImpl*>& seen, int64_t& freed) {
  for (torch::jit::Node* node : block->nodes()) {
    for (torch::jit::Block* sub : node->blocks()) walk(sub, seen, freed);
    if (node->kind() != c10::prim::Constant) continue;
    auto value = torch::jit::toIValue(node->output());
    if (value && is_packed_linear(*value)) release(*value, seen, freed);
  }
}

}  // namespace

// `module` is a loaded torch::jit::Module (tch's CModule). Returns the bytes freed (0 where the
// engine is not oneDNN), or -1 when libtorch threw. Returns freed heap pages to the OS as well:
// the load's temporary buffers otherwise stay in the allocator's arenas (0.4-0.5 GiB for the 3B).
extern "C" int64_t graspd_release_packed_originals(void* module) {
  try {
    int64_t freed = 0;
    if (at::globalContext().qEngine() == at::QEngine::ONEDNN) {
      auto* m = static_cast<torch::jit::Module*>(module);
      std::unordered_set<c10::StorageImpl*> seen;
      for (const auto& method : m->get_methods()) walk(method.graph()->block(), seen, freed);
      // A package that was not frozen keeps them as attributes instead.
      for (const auto& sub : m->modules()) {
        for (const auto& attr : sub.named_attributes(/*recurse=*/false)) {
          if (is_packed_linear(attr.value)) release(attr.value, seen, freed);
        }
      }
    }
#ifdef __GLIBC__
    malloc_trim(0);
#endif
    return freed;
  } catch (...) {
    return -1;
  }
}
