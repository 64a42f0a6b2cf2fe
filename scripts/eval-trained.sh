#!/usr/bin/env bash
# A trained model's figures (docs/trained-model.md), reproducibly:
#   1. 300 held-out scenes of each split (seed 1001; the training set is seed 1), scored with
#      VCoT's metric for the fp32, int8 and bf16 packages side by side (per-object tables, failure images);
#   2. the simulated cell: N commands per camera set-up, closed loop, with the fp32 package, and the
#      same N naming an object that is not on the table (--absent: the right answer is a refusal).
# Usage: scripts/eval-trained.sh [OUT] (default out/eval-trained); SCENES=300 TRIALS=50 by default;
# FP32 / INT8 / BF16: the packages (default target/models/sees-fast-{fp32,int8,bf16}; set-up exports the
# first two from models/trained/sees-fast, this script the bf16 one if it is missing).
# Needs a release build (cargo build --release).
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-out/eval-trained}"
scenes="${SCENES:-300}"
trials="${TRIALS:-50}"
bin=target/release/graspd
fp32="${FP32:-target/models/sees-fast-fp32}"
int8="${INT8:-target/models/sees-fast-int8}"
bf16="${BF16:-target/models/sees-fast-bf16}"
trained=models/trained/sees-fast
# (re-exported when the checkpoint or the exporter is newer than the package)
if [ -z "${BF16:-}" ] && { [ ! -e "$bf16/manifest.json" ] || [ "$trained/model.safetensors" -nt "$bf16/manifest.json" ] \
  || [ models/vcot/export.py -nt "$bf16/manifest.json" ]; }; then
  .venv/bin/python models/export.py --checkpoint "$trained" --out "$bf16" --dtype bf16 \
    --verify-image firmware_config/recorded-sim/frame_000.png --verify-object cup 2>&1 | tail -n 1 || true
fi
models=(--model "$fp32" --model "$int8")
# A bf16 export that fails its parity check leaves no manifest.json: then fp32 and int8 only.
if [ -e "$bf16/manifest.json" ]; then models+=(--model "$bf16"); else echo "no bf16 package at $bf16: scoring fp32 and int8" >&2; fi
mkdir -p "$out"
for split in seen unseen-colour unseen-background unseen-clutter; do
  ds="data/eval-$split-$scenes"
  [ -e "$ds/labels.jsonl" ] || "$bin" sim dataset --split "$split" --scenes "$scenes" --seed 1001 --out "$ds" --jobs 2
  "$bin" eval "${models[@]}" --dataset "$ds" \
    --out "$out/$split" --json > "$out/eval-$split.json"
  "$bin" eval "${models[@]}" --dataset "$ds" \
    --out "$out/$split" --resume > "$out/eval-$split.txt" 2>/dev/null
done
for setup in eye-to-hand eye-in-hand; do
  "$bin" sim trial --model "$fp32" --setup "$setup" --trials "$trials" --seed 1001 \
    --out "$out/trial-$setup" --json > "$out/trial-$setup.json"
  # The same scenes, each command naming an object that is not on the table.
  "$bin" sim trial --model "$fp32" --setup "$setup" --trials "$trials" --seed 1001 --absent \
    --json > "$out/trial-absent-$setup.json" || true
done
python3 - "$out" <<'PY'
import json, sys, pathlib
out = pathlib.Path(sys.argv[1])
n = len(json.loads((out / "eval-seen.json").read_text())["models"])
names = ["fp32", "int8", "bf16"][:n]
print("| split | " + " | ".join(f"{m} success" for m in names) + " | fp32 box IoU >= 0.5 | samples |")
print("|---|" + "---|" * (n + 2))
for split in ("seen", "unseen-colour", "unseen-background", "unseen-clutter"):
    r = json.loads((out / f"eval-{split}.json").read_text())
    a = r["models"][0]
    print(f"| {split} | " + " | ".join(f"{m['success_rate']:.1%}" for m in r["models"]) + " | "
          f"{a['box_iou_050'][0] / a['box_iou_050'][1]:.1%} | {a['samples']} |")
print()
print("| set-up | success | wrong object | position error median / p90 (mm) | yaw error median / p90 (deg) |")
print("|---|---|---|---|---|")
for setup in ("eye-to-hand", "eye-in-hand"):
    t = json.loads((out / f"trial-{setup}.json").read_text())
    f = lambda v: "-" if v is None else f"{v:.1f}"
    print(f"| {setup} | {t['success_rate']:.0%} of {t['trials']} | {t['wrong_object_rate']:.0%} | "
          f"{f(t['position_error_mm_median'])} / {f(t['position_error_mm_p90'])} | "
          f"{f(t['yaw_error_deg_median'])} / {f(t['yaw_error_deg_p90'])} |")
print()
print("| set-up, naming absent objects | refused (right) | another object grasped | missed / failed |")
print("|---|---|---|---|")
for setup in ("eye-to-hand", "eye-in-hand"):
    t = json.loads((out / f"trial-absent-{setup}.json").read_text())
    print(f"| {setup} | {t['success_rate']:.0%} of {t['trials']} | {t['wrong_object_rate']:.0%} | "
          f"{t['missed']} / {t['failed']} |")
PY
