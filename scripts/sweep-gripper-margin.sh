#!/usr/bin/env bash
# Commissioning in the simulated cell: how wide to open the gripper before the descent.
# The plan opens to the predicted grasp width + [arm] gripper_margin_m (capped by the stroke);
# the margin has to cover the perception's position and width errors, or a finger lands on the
# object, and not be so wide that fingers land on its neighbours. This runs the closed-loop
# trial for each margin and camera set-up and prints one table (docs/trained-model.md).
# Usage: scripts/sweep-gripper-margin.sh [MODEL] (default target/models/sees-fast-fp32);
# MARGINS="0.01 0.02 0.03 0.04 0.085" TRIALS=100 SEED=1001 CONFIG=firmware_config/graspd.toml.
# Needs a release build (cargo build --release).
set -euo pipefail
cd "$(dirname "$0")/.."
model="${1:-target/models/sees-fast-fp32}"
margins="${MARGINS:-0.01 0.02 0.03 0.04 0.085}"
trials="${TRIALS:-100}"
seed="${SEED:-1001}"
config="${CONFIG:-firmware_config/graspd.toml}"
bin=target/release/graspd
# The variant sits beside the config, so its relative paths (intrinsics, package) still resolve.
variant="$(dirname "$config")/.sweep-margin.toml"
out="$(mktemp -d)"
trap 'rm -rf "$out" "$variant"' EXIT
grep -q '^gripper_margin_m = ' "$config" || { echo "$config has no gripper_margin_m line" >&2; exit 2; }
echo "| gripper_margin_m | set-up | success | wrong object | missed | failed (a finger hit something) | refused |"
echo "|---|---|---|---|---|---|---|"
for m in $margins; do
  sed "s/^gripper_margin_m = .*/gripper_margin_m = $m/" "$config" > "$variant"
  for setup in eye-to-hand eye-in-hand; do
    "$bin" sim trial --config "$variant" --model "$model" --setup "$setup" --trials "$trials" \
      --seed "$seed" --json > "$out/t.json" 2>/dev/null
    python3 - "$out/t.json" "$m" "$setup" <<'PY'
import json, sys
t = json.load(open(sys.argv[1]))
print(f"| {sys.argv[2]} | {sys.argv[3]} | {t['success_rate']:.0%} of {t['trials']} | "
      f"{t['wrong_object_rate']:.0%} | {t['missed']} | {t['failed']} | {t['refused']} |")
PY
  done
done
