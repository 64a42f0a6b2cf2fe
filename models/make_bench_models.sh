#!/usr/bin/env bash
# Build the "small" benchmark models (68.9 M params, real ids and 257216-row vocabulary) under OUT
# (default <repo>/target/bench): a checkpoint whose seed gives a valid query on the demo frame
# (with the fp32 reference and with the int8 package),
# and fp32 + int8 model packages, each parity-checked against the reference after export.
# Takes ~2-3 min on the shared 2-core box; skips what already exists (delete OUT to rebuild).
# PRESET=layer3b builds the same from the released model's layer shapes instead (one layer of
# each, ~4.8 GB checkpoint, ~20 min): target/bench/layer3b-mlp{,-fp32,-int8}. PRESET=depth4: four
# layers of each (~6.1 GB checkpoint, ~17 GB in all).
# Usage: [PRESET=small|layer3b|depth4] models/make_bench_models.sh [OUT]
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(dirname "$here")"
py="${PYTHON:-$repo/.venv/bin/python}"
out="${1:-$repo/target/bench}"
frame="$repo/firmware_config/recorded/frame_000.png"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PYTHONWARNINGS=ignore TRANSFORMERS_VERBOSITY=error
preset="${PRESET:-small}"
mkdir -p "$out"
ckpt="$out/$preset-mlp"
seed=0
while :; do
  if [ ! -f "$ckpt/model.safetensors" ]; then
    # The official layout (tokenizer beside the folder), with a separate head so that queries decode.
    "$py" "$here/make_checkpoint.py" --preset "$preset" --head mlp --seed "$seed" --out "$ckpt" \
      --untied-head --require-valid "$frame" cup
  fi
  for q in fp32 int8; do
    pkg="$ckpt-$q"
    # Re-export when the exporter changed since (its format version, or just its code).
    want=$(sed -n 's/^FORMAT_VERSION = \([0-9]*\).*/\1/p' "$here/vcot/export.py")
    if [ -f "$pkg/manifest.json" ] && grep -q "\"format_version\": $want," "$pkg/manifest.json" &&
       [ "$pkg/manifest.json" -nt "$here/vcot/export.py" ] && [ "$pkg/manifest.json" -nt "$here/vcot/common.py" ] &&
       [ "$pkg/manifest.json" -nt "$ckpt/model.safetensors" ]; then
      continue
    fi
    extra=(); [ "$q" = int8 ] && extra=(--quantize int8)
    [ -d "$ckpt-tokenizer" ] && extra+=(--tokenizer "$ckpt-tokenizer")  # older bench folders hold their own
    start=$(date +%s)
    "$py" "$here/export.py" --checkpoint "$ckpt" --out "$pkg" "${extra[@]}" \
      --verify-image "$frame" --verify-object cup
    echo "export $q: $(( $(date +%s) - start )) s" >&2
  done
  # The seed was chosen on the fp32 reference. int8 rounding (its kernels differ between CPUs)
  # can move a <loc> token far enough to make the box degenerate (seen on an AVX-512 CPU without
  # VNNI), and the bench skips a package whose query is refused. So the int8 package must give
  # a grasp too, or the next seed is tried.
  # reference.py exits 2 for a refused query; any other failure is an error, not a reason to
  # throw this checkpoint away.
  rc=0; "$py" "$here/reference.py" --package "$ckpt-int8" --image "$frame" --object cup >/dev/null || rc=$?
  [ "$rc" -eq 0 ] && break
  [ "$rc" -eq 2 ] || { echo "reference.py failed on $ckpt-int8 (exit $rc)" >&2; exit 1; }
  used=$("$py" -c 'import json,sys; print(json.load(open(sys.argv[1]))["graspd_random_checkpoint"]["seed"])' "$ckpt/config.json")
  echo "seed $used: the int8 package refuses the demo query; trying seeds from $((used + 1))" >&2
  [ "$used" -lt 200 ] || { echo "no seed below 200 gives a valid int8 query" >&2; exit 1; }
  seed=$((used + 1))
  rm -rf "$ckpt" "$ckpt-fp32" "$ckpt-int8"
done
echo "bench models in $out: $preset-mlp (checkpoint), $preset-mlp-fp32, $preset-mlp-int8 (packages)" >&2
