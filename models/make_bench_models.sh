#!/usr/bin/env bash
# Build the "small" benchmark models (68.9 M params, real ids and 257216-row vocabulary) under OUT
# (default <repo>/target/bench): a checkpoint whose seed gives a valid query on the demo frame,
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
if [ ! -f "$out/$preset-mlp/model.safetensors" ]; then
  "$py" "$here/make_checkpoint.py" --preset "$preset" --head mlp --seed 0 --out "$out/$preset-mlp" \
    --require-valid "$frame" cup
fi
for q in fp32 int8; do
  pkg="$out/$preset-mlp-$q"
  # Re-export when the exporter changed since (its format version, or just its code).
  want=$(sed -n 's/^FORMAT_VERSION = \([0-9]*\).*/\1/p' "$here/export.py")
  if [ -f "$pkg/manifest.json" ] && grep -q "\"format_version\": $want," "$pkg/manifest.json" &&
     [ "$pkg/manifest.json" -nt "$here/export.py" ] && [ "$pkg/manifest.json" -nt "$here/vcot_common.py" ]; then
    continue
  fi
  extra=(); [ "$q" = int8 ] && extra=(--quantize int8)
  start=$(date +%s)
  "$py" "$here/export.py" --checkpoint "$out/$preset-mlp" --out "$pkg" "${extra[@]}" \
    --verify-image "$frame" --verify-object cup
  echo "export $q: $(( $(date +%s) - start )) s" >&2
done
echo "bench models in $out: $preset-mlp (checkpoint), $preset-mlp-fp32, $preset-mlp-int8 (packages)" >&2
