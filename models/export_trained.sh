#!/usr/bin/env bash
# Export the committed trained checkpoint (models/trained/vcot-learn) into fp32 and int8 model
# packages under OUT (default: <repo>/target/packages/vcot-learn-{fp32,int8}).
# Idempotent: a package whose STAMP (hash of the checkpoint and the exporter) matches is kept,
# so a rerun is a no-op (~0.1 s); a fresh export takes ~1 min on 2 cores.
# Usage: models/export_trained.sh [OUT] [--force]
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(dirname "$here")"
py="${PYTHON:-$repo/.venv/bin/python}"
out="${1:-$repo/target/packages}"
force="${2:-}"
ckpt="$here/trained/vcot-learn"
[ -f "$ckpt/model.safetensors" ] || { echo "export_trained: no checkpoint in $ckpt" >&2; exit 1; }
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PYTHONWARNINGS=ignore TRANSFORMERS_VERBOSITY=error
stamp=$(cat "$ckpt/config.json" "$ckpt/model.safetensors" "$ckpt/tokenizer.json" \
  "$here/export.py" "$here/vcot_common.py" "$here/reference.py" | sha256sum | cut -c1-16)
for q in fp32 int8; do
  pkg="$out/vcot-learn-$q"
  if [ "$force" != "--force" ] && [ -f "$pkg/manifest.json" ] && [ "$(cat "$pkg/STAMP" 2>/dev/null)" = "$stamp" ]; then
    echo "$pkg is up to date (STAMP $stamp)" >&2
    continue
  fi
  rm -rf "$pkg"
  args=(--checkpoint "$ckpt" --out "$pkg" --verify-image "$repo/firmware_config/recorded/frame_000.png" --verify-object cup)
  [ "$q" = int8 ] && args+=(--quantize int8)
  "$py" "$here/export.py" "${args[@]}" 2>&1 | tail -n 2
  echo "$stamp" > "$pkg/STAMP"
done
