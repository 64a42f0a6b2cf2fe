// libtorch's CPU profiler (Kineto, as torch.profiler in Python) around a stretch of Rust code:
// per operator, the number of calls and their summed inclusive time. tch has no binding for it.
// `cargo bench --bench vcot -- PKG --profile N` uses it to measure where a Rust query's time
// goes, e.g. the Linear layers' share, which bounds what int8 can gain (models/int8_ceiling.py).
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <map>
#include <set>
#include <string>
#include <utility>

#include <torch/csrc/autograd/profiler_kineto.h>

namespace {
namespace kineto = torch::autograd::profiler;
namespace impl = torch::profiler::impl;

const std::set<impl::ActivityType> kCpu{impl::ActivityType::CPU};
}  // namespace

// 0: profiling from now on (this thread and libtorch's intra-op threads); 1: it could not start.
extern "C" int graspd_profile_start() {
  try {
    const impl::ProfilerConfig config(impl::ProfilerState::KINETO);
    kineto::prepareProfiler(config, kCpu);
    kineto::enableProfiler(config, kCpu);
    return 0;
  } catch (...) {
    return 1;
  }
}

// Stops profiling and writes "name\tcalls\tnanoseconds\n" per operator into buf (at most cap
// bytes, NUL-terminated), or "!reason" on failure. Returns the length of the whole text, so a
// caller whose buffer was too small can tell.
extern "C" std::size_t graspd_profile_stop(char* buf, std::size_t cap) {
  std::string text;
  try {
    const auto result = kineto::disableProfiler();
    std::map<std::string, std::pair<uint64_t, uint64_t>> by_name;
    for (const auto& e : result->events()) {
      auto& [calls, ns] = by_name[e.name()];
      calls += 1;
      ns += e.durationNs();
    }
    for (const auto& [name, v] : by_name) {
      text += name + "\t" + std::to_string(v.first) + "\t" + std::to_string(v.second) + "\n";
    }
  } catch (const std::exception& e) {
    text = std::string("!") + e.what();
  } catch (...) {
    text = "!unknown error";
  }
  if (cap > 0) {
    const std::size_t n = text.size() < cap - 1 ? text.size() : cap - 1;
    std::memcpy(buf, text.data(), n);
    buf[n] = '\0';
  }
  return text.size();
}
