// Select libtorch's quantized engine by its c10::QEngine number. tch only offers
// FBGEMM and QNNPACK; int8 packages exported for onednn need ONEDNN (3). The engine
// applies to quantized weights packed afterwards, i.e. to modules loaded afterwards.
#include <algorithm>
#include <ATen/Context.h>

extern "C" int graspd_set_qengine(int id) {
  try {
    auto engine = static_cast<c10::QEngine>(id);
    const auto& supported = at::globalContext().supportedQEngines();
    if (std::find(supported.begin(), supported.end(), engine) == supported.end()) return 1;
    at::globalContext().setQEngine(engine);
    return 0;
  } catch (...) {
    return 2;
  }
}
