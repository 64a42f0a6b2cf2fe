#!/usr/bin/env bash
# VCoT query latency: the Rust runtime against the Python reference, on the same
# generated checkpoint (default the "small" preset: 68.9 M parameters, real 257216-entry
# vocabulary), fp32 and int8, THREADS (default 1) libtorch threads for both, same machine, same run. Prints ratios.
#   N=9 [BURST=1] [THREADS=1] [PRESET=small|layer3b|depth4] scripts/bench-vcot.sh
# Then models/int8_ceiling.py: the most an int8 package can gain over fp32 on this CPU.
# BURST=K: K back-to-back queries per run and iteration, the median one kept (K=3: warm process).
# PRESET=layer3b: the released model's layer shapes, one layer each; depth4: four of each
# (see models/make_checkpoint.py).
# benches/vcot.rs runs the Python side too, one query at a time between its own, and prints
# ratios taken within each iteration: this VM's speed drifts by 10-20 % over minutes.
set -euo pipefail
cd "$(dirname "$0")/.."
N="${N:-9}"
T="${THREADS:-1}"  # libtorch intra-op threads, the same for Python and Rust
export OMP_NUM_THREADS="$T" MKL_NUM_THREADS="$T" PYTHONWARNINGS=ignore TRANSFORMERS_VERBOSITY=error
P="${PRESET:-small}"
PRESET="$P" models/make_bench_models.sh target/bench
b=target/bench/$P-mlp
cargo build --release --bench vcot 2>/dev/null || cargo build --release --bench vcot
# hf-sdpa is the reference of the targets: SDPA is the released model's inference attention.
runs=(--python "hf-sdpa=--checkpoint $b")
if [ "$P" = small ]; then  # layer3b/depth4: one 5-6 GB Python process beside the two packages fits in RAM, five do not
  runs+=(--python "hf-eager=--checkpoint $b --attention eager"
         --python "ts-fp32=--package $b-fp32" --python "ts-int8=--package $b-int8")
fi
out=$(mktemp)
trap 'rm -f "$out"' EXIT
cargo bench --bench vcot -- "$b-fp32" "$b-int8" --iters "$N" --burst "${BURST:-1}" --threads "$T" --profile 5 "${runs[@]}" 2>/dev/null | tee "$out"
# What int8 can gain here at most: the Linear layers' share of the fp32 query (the Rust one, from
# the profile above), and int8 over fp32 at their shapes on this CPU (see models/int8_ceiling.py).
share=$(sed -n "s/^linear_share rust $P-mlp-fp32 = \([0-9.]*\).*/\1/p" "$out")
echo
.venv/bin/python models/int8_ceiling.py --package "$b-fp32" --threads "$T" ${share:+--linear-share "$share"} 2>/dev/null
