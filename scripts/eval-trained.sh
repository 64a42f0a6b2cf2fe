#!/usr/bin/env bash
# The trained default model's full eval (issue 17 part 5): N held-out scenes of each split
# (default 300), rendered with seeds training never used, scored by `graspd eval` (VCoT metric:
# IoU >= 0.25 and angle <= 30 deg) for the fp32 and int8 packages side by side. Prints the
# per-object tables and the box-IoU rate; failure images go to OUT/<split>/failures/.
# Usage: scripts/eval-trained.sh [N] [OUT]     (GRASPD=target/release/graspd renders faster)
set -euo pipefail
cd "$(dirname "$0")/.."
n="${1:-300}"
out="${2:-out/eval-trained}"
bin="${GRASPD:-target/debug/graspd}"
pk=target/packages
for split in seen unseen-colour unseen-background unseen-clutter; do
  ds="$out/data-$split"
  [ -f "$ds/labels.jsonl" ] || "$bin" sim dataset --split "$split" --scenes "$n" --seed 9000017 --jobs 2 \
      --config firmware_config/graspd.toml --out "$ds" >/dev/null
  echo "== $split ($n scenes)"
  "$bin" eval --model "$pk/vcot-learn-fp32" --model "$pk/vcot-learn-int8" --dataset "$ds" --out "$out/$split"
done
