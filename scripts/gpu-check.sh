#!/usr/bin/env bash
# GPU check of graspd's model packages (models/vcot/gpu_check.py), for a CUDA machine with
# PyTorch and models/requirements.txt's packages (transformers, tokenizers, safetensors, numpy,
# pillow); no Rust toolchain, no network, no model download.
#
# What it does: writes a random-weight checkpoint with the released PaliGemma2-3B-224 shapes
# (preset full3b: 27 SigLIP + 26 Gemma2 layers, real vocabulary; 3.6 B parameters), exports a
# model package on the GPU in bf16, runs one VCoT query (synthetic tabletop scene, "cup")
# through the package's TorchScript modules (as the graspd runtime calls them) and through the
# HF transformers reference on the same GPU, checks that detect tokens, box, crop and grasp are
# equal, and times both (median and p90 of 20 queries after 3 warm-up ones).
#
# Expected run time on one H100: about 3-4 minutes (checkpoint ~1 min, export ~1-2 min, loads
# ~30 s, queries well under a minute); it shortens or skips the timing loops (HF's first) to
# finish within --budget-s 480. Needs ~25 GB RAM, ~17 GB disk under target/, ~17 GB of GPU memory;
# it checks these first. The checkpoint and package are deleted at the end (--keep keeps them).
#
# Usage:   scripts/gpu-check.sh [ARGS]        (defaults: --device cuda --preset full3b; later
#          arguments override them, e.g. --head lm, --dtype fp32, --queries 50; see --help)
# Exit:    0 PASS (equal), 1 FAIL (package and reference differ), 2 ERROR (did not finish).
# Paste back: everything the run printed (it is also in target/gpu-check.log), and
#          target/gpu-check/gpu_check.json (the device, versions, timings, equality flags and,
#          on a failure, the diagnostics or the traceback).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -x .venv/bin/python ]; then py=.venv/bin/python; else py=python3; fi
# models/ on the path: works without the editable install (scripts/setup.sh) too.
export PYTHONPATH="models${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONUNBUFFERED=1
mkdir -p target
"$py" -m vcot.gpu_check --device cuda --preset full3b "$@" 2>&1 | tee target/gpu-check.log
