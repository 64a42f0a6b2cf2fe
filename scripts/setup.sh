#!/usr/bin/env bash
# One-time, idempotent set-up of a fresh Debian 12 machine for graspd:
# Debian packages, the project venv with torch==2.13.0 (libtorch for tch, and
# the Python exporter/reference), the generated tiny models and fixtures, and
# the Rust build. Downloads only from the package registries.
set -euo pipefail
cd "$(dirname "$0")/.."

step() { printf '\n== %s\n' "$*"; }
SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"

# A fresh set-up takes about 9 GB (venv 4 GB, target/ with both feature sets, the camera
# VM's kernel). A full disk shows up late and obscurely (a linker's bus error), so say it now.
free_kb=$(df -Pk . | awk 'NR==2 {print $4}')
if [ ! -e .venv/.graspd-ok ] && [ "$free_kb" -lt $((12 * 1024 * 1024)) ]; then
  printf 'warning: only %s GB free on %s; set-up and tests need about 9 GB\n' \
    "$((free_kb / 1024 / 1024))" "$(df -P . | awk 'NR==2 {print $6}')" >&2
fi

# protoc for the Kortex .proto files; libclang for the v4l2 bindings; QEMU and friends for
# the real-kernel V4L2 capture test (tests/camera/); PocketSphinx, ALSA, espeak-ng and sox
# for voice commands and their tests; AprilTag for hand-eye sample collection; libjpeg-turbo
# for Pillow-exact JPEG decoding (src/camera/jpeg_turbo.c).
APT_PKGS=(protobuf-compiler libclang-dev pkg-config
          qemu-system-x86 cpio kmod bc make binutils
          libpocketsphinx3 libsphinxbase3 pocketsphinx-en-us alsa-utils espeak-ng sox
          libapriltag-dev libjpeg62-turbo-dev)
missing=()
for p in "${APT_PKGS[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if [ ${#missing[@]} -gt 0 ]; then
  step "apt: ${missing[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

# Python venv: torch 2.13.0 is both libtorch for tch (LIBTORCH=.venv/libtorch, see
# .cargo/config.toml) and the exporter's torch. transformers is for the reference.
if [ ! -e .venv/.graspd-ok ]; then
  step "python venv (.venv) with torch==2.13.0"
  python3 -m venv .venv
  .venv/bin/pip install -q uv
  # --no-cache: the wheels are not kept a second time beside the venv (4.7 GB);
  # triton is excluded: it serves only torch.compile on GPUs, which nothing here uses (0.7 GB).
  .venv/bin/uv pip install --python .venv/bin/python --native-tls -q --no-cache \
    --excludes models/requirements-exclude.txt -r models/requirements.txt
  touch .venv/.graspd-ok
fi
# The Python code is one package, models/vcot (models/README.md), installed in editable mode so that
# `import vcot` works from any folder. Offline: the venv's setuptools builds it. Skipped when the
# venv already imports this checkout's (also a venv made before the package existed gets it).
repo=$(pwd -P)
vcot_at=$(cd / && "$repo/.venv/bin/python" -c 'import vcot; print(vcot.__path__[0])' 2>/dev/null || true)
if [ "$vcot_at" != "$repo/models/vcot" ]; then
  step "python package vcot (pip install -e models)"
  .venv/bin/uv pip install --python .venv/bin/python -q --no-cache --no-deps --no-build-isolation -e models
fi
ln -sfn "$(cd .venv && ls -d lib/python3*/site-packages/torch)" .venv/libtorch

step "generated models and fixtures (target/fixtures)"
bash models/make_fixtures.sh target/fixtures

# The trained default model (docs/trained-model.md): its checkpoint is committed in
# models/trained/sees-fast/ (with the command that reproduces it); its fp32 and int8 packages
# are exported from it here, each checked token for token against the Python reference.
trained=models/trained/sees-fast
for q in fp32 int8; do
  pkg="target/models/sees-fast-$q"
  # (re-exported when the checkpoint or the exporter is newer than the package)
  if [ ! -e "$pkg/manifest.json" ] || [ "$trained/model.safetensors" -nt "$pkg/manifest.json" ] \
    || [ models/vcot/export.py -nt "$pkg/manifest.json" ]; then
    step "trained default model: $pkg"
    # int8: every Linear but Gemma2's down_proj (export.py prepare_model: 3.7 points of unseen-background success)
    quant=(); [ "$q" = int8 ] && quant=(--quantize int8 --keep-float down_proj)
    # Verified on the shipped frame's cup: the trained model answers "not in view" (no turn 2 to
    # check) on export.py's default scene, whose objects are not the cell's.
    .venv/bin/python models/export.py --checkpoint "$trained" --out "$pkg" "${quant[@]}" \
      --verify-image firmware_config/recorded-sim/frame_000.png --verify-object cup 2>&1 | tail -n 1
  fi
done
# The kind check (docs/trained-model.md): a crop classifier trained apart from the model,
# committed in models/trained/kind-check; exported with the verify cases graspd checks on load.
kc=models/trained/kind-check
if [ ! -e target/models/kind-check/manifest.json ] || [ "$kc/weights.safetensors" -nt target/models/kind-check/manifest.json ] \
  || [ models/vcot/kind_check.py -nt target/models/kind-check/manifest.json ]; then
  step "kind check: target/models/kind-check"
  .venv/bin/python models/train_kind_check.py export --weights "$kc" --out target/models/kind-check
fi

step "cargo build"
cargo build --locked 2>&1 | tail -n 3

# A real Triton Inference Server (CPU-only, from PyPI's nvidia-pytriton wheel) for the remote
# backend's tests and models/tests/test_triton.py; scripts/triton-serve.sh runs it.
step "triton server: target/triton"
scripts/setup-triton.sh
