#!/usr/bin/env bash
# The whole test suite, from a fresh machine: set-up, then every test.
# .ci/run calls exactly this.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
# One libtorch thread per test process: the suite runs tests in parallel on 2 cores.
export OMP_NUM_THREADS=1
echo "== cargo test (default features: libtorch)"
cargo test --locked
echo "== the VCoT bench, one iteration on the tiny packages (a smoke run: debug-build timings mean nothing)"
cargo test --locked --bench vcot -- --iters 1 --profile 1 --python "hf-sdpa=--checkpoint target/fixtures/checkpoints/tiny-mlp"
echo "== cargo test --no-default-features (no libtorch; includes the QEMU V4L2 capture test)"
cargo test --locked --no-default-features
# That run left its no-libtorch binary at target/debug/graspd, and the README's main job
# needs the libtorch one. Both builds share target/ (a second target dir would rebuild every
# dependency: minutes of CI); `cargo build` relinks nothing, it copies the up-to-date
# libtorch binary back (under a second).
echo "== target/debug/graspd: the libtorch build again"
cargo build --locked
if ! ldd target/debug/graspd | grep -q libtorch; then
    echo "target/debug/graspd is not the libtorch build" >&2
    exit 1
fi
echo "== python: generator, reference, exporter"
.venv/bin/python -m pytest -q models/tests
