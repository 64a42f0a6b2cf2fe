#!/usr/bin/env bash
# VCoT query latency: the Rust runtime against the Python reference, on the same
# generated "small" checkpoint (68.9 M parameters, real 257216-entry vocabulary),
# fp32 and int8, one thread, same machine, same run. Prints ratios.
#   N=7 scripts/bench-vcot.sh
set -euo pipefail
cd "$(dirname "$0")/.."
N="${N:-7}"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PYTHONWARNINGS=ignore TRANSFORMERS_VERBOSITY=error
models/make_bench_models.sh target/bench
frame=firmware_config/recorded/frame_000.png
median_ms() {
  .venv/bin/python models/reference.py "$@" --image "$frame" --object cup --repeat "$N" --threads 1 --json 2>/dev/null |
    .venv/bin/python -c 'import json, sys; print(json.load(sys.stdin)["timings_ms"]["total"])'
}
echo "python: HF transformers reference (fp32 checkpoint)" >&2
hf=$(median_ms --checkpoint target/bench/small-mlp)
echo "python: the packages' TorchScript (fp32, int8)" >&2
ts32=$(median_ms --package target/bench/small-mlp-fp32)
ts8=$(median_ms --package target/bench/small-mlp-int8)
cargo bench --bench vcot -- target/bench/small-mlp-fp32 target/bench/small-mlp-int8 \
  --iters "$N" --threads 1 --python-ms "$hf,$ts32,$ts8"
