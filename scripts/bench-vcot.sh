#!/usr/bin/env bash
# VCoT query latency: the Rust runtime against the Python reference, on the same
# generated "small" checkpoint (68.9 M parameters, real 257216-entry vocabulary),
# fp32 and int8, THREADS (default 1) libtorch threads for both, same machine, same run. Prints ratios.
#   N=9 [THREADS=1] [PRESET=small|layer3b] scripts/bench-vcot.sh
# PRESET=layer3b: the released model's layer shapes, one layer each (see models/make_checkpoint.py).
# The HF reference is measured before and after the Rust runs and the mean of the two
# medians is the baseline: this VM's speed drifts by 10-20 % over minutes.
set -euo pipefail
cd "$(dirname "$0")/.."
N="${N:-9}"
T="${THREADS:-1}"  # libtorch intra-op threads, the same for Python and Rust
export OMP_NUM_THREADS="$T" MKL_NUM_THREADS="$T" PYTHONWARNINGS=ignore TRANSFORMERS_VERBOSITY=error
P="${PRESET:-small}"
PRESET="$P" models/make_bench_models.sh target/bench
frame=firmware_config/recorded/frame_000.png
median_ms() {
  .venv/bin/python models/reference.py "$@" --image "$frame" --object cup --repeat "$N" --threads "$T" --json 2>/dev/null |
    .venv/bin/python -c 'import json, sys; print(json.load(sys.stdin)["timings_ms"]["total"])'
}
cargo build --release --bench vcot 2>/dev/null || cargo build --release --bench vcot
echo "python: HF transformers reference (fp32 checkpoint; SDPA, as the released model's inference)" >&2
hf1=$(median_ms --checkpoint target/bench/$P-mlp)
eager=$(median_ms --checkpoint target/bench/$P-mlp --attention eager)
echo "python: the packages' TorchScript (fp32, int8)" >&2
ts32=$(median_ms --package target/bench/$P-mlp-fp32)
ts8=$(median_ms --package target/bench/$P-mlp-int8)
out=$(cargo bench --bench vcot -- target/bench/$P-mlp-fp32 target/bench/$P-mlp-int8 --iters "$N" --threads "$T" \
  --python-ms "$ts32,$ts8" 2>/dev/null)
hf2=$(median_ms --checkpoint target/bench/$P-mlp)
hf=$(.venv/bin/python -c "print(($hf1 + $hf2) / 2)")
echo "$out"
echo "python HF reference, SDPA: ${hf1} ms before and ${hf2} ms after the Rust runs (mean ${hf}); eager attention: ${eager} ms"
rust32=$(echo "$out" | sed -n 's/.*rust fp32 \([0-9.]*\) \/ int8.*/\1/p')
.venv/bin/python -c "print(f'rust fp32 / python HF reference      = {$rust32 / $hf:.3}   (vs eager: {$rust32 / $eager:.3})')"
