#!/usr/bin/env bash
# Build graspd's test fixtures (tiny random checkpoints, model packages fp32+int8 for both heads,
# test scenes, reference outputs) under OUT (default: <repo>/target/fixtures, git-ignored).
# Idempotent: a rerun with unchanged generator sources is a no-op (see make_fixtures.py STAMP).
# Usage: models/make_fixtures.sh [OUT] [--force]
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(dirname "$here")"
py="${PYTHON:-$repo/.venv/bin/python}"
out="${1:-$repo/target/fixtures}"
shift || true
# One thread: the build machine's cores are shared, and libtorch is erratic when oversubscribed.
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PYTHONWARNINGS=ignore TRANSFORMERS_VERBOSITY=error
start=$(date +%s)
"$py" "$here/make_fixtures.py" "$out" "$@"
echo "make_fixtures: done in $(( $(date +%s) - start )) s -> $out" >&2
