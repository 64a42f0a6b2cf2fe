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
echo "== python: generator, reference, exporter"
.venv/bin/python -m pytest -q models/tests
