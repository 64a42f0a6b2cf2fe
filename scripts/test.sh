#!/usr/bin/env bash
# The whole test suite, from a fresh machine: set-up, then every test.
# .ci/run calls exactly this.
set -euo pipefail
cd "$(dirname "$0")/.."
# Formatting first: a second, cheap, and the first thing a reviewer would ask for.
if cargo fmt --version >/dev/null 2>&1; then
    echo "== cargo fmt --check"
    cargo fmt --check
else
    echo "== cargo fmt --check: skipped, rustfmt is not installed (rustup component add rustfmt)" >&2
fi
./scripts/setup.sh
# One libtorch thread per test process: the suite runs tests in parallel on 2 cores.
export OMP_NUM_THREADS=1
# The no-libtorch run goes first: cargo copies a binary to target/debug/graspd-model only when
# it builds it, so the build that runs last owns that path, and the README's main job needs
# the libtorch one. (Both builds share target/: a second target dir would rebuild every
# dependency, minutes of CI.)
echo "== cargo test --no-default-features (no libtorch; includes the QEMU V4L2 capture test)"
cargo test --locked --no-default-features
echo "== cargo test (default features: libtorch)"
cargo test --locked
if cargo clippy --version >/dev/null 2>&1; then
    echo "== cargo clippy (default features, every target; warnings are errors)"
    cargo clippy --locked --all-targets -- -D warnings
else
    echo "== cargo clippy: skipped, clippy is not installed (rustup component add clippy)" >&2
fi
echo "== the VCoT bench, one iteration on the tiny packages (a smoke run: debug-build timings mean nothing)"
cargo test --locked --bench vcot -- --iters 1 --profile 1 --fallback-box --python "hf-sdpa=--checkpoint target/fixtures/checkpoints/tiny-mlp"
echo "== the kind-check bench, two iterations on the shipped packages (a smoke run)"
cargo test --locked --bench kind_check -- --iters 2
echo "== the client-start bench, two rounds (a smoke run): graspd's stop against graspd-model's"
cargo test --locked --bench client_start -- --iters 2
echo "== target/debug/graspd-model is the libtorch build (the README's main job runs it)"
if ! ldd target/debug/graspd-model | grep -q libtorch; then
    # A target/ where the libtorch binary was already built (not a fresh clone): relink it.
    touch src/bin/graspd-model/main.rs
    cargo build --locked
fi
if ! ldd target/debug/graspd-model | grep -q libtorch; then
    echo "target/debug/graspd-model is not the libtorch build" >&2
    exit 1
fi
echo "== python: generator, reference, exporter"
.venv/bin/python -m pytest -q models/tests
