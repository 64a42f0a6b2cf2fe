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
echo "== cargo test --no-default-features (no libtorch; the QEMU V4L2 capture test is built here, run below)"
# Every target but camera_vm, whose VM (QEMU's TCG: one busy core for ~4 minutes) runs beside
# the Python tests (one core too) instead of alone.
cargo test --locked --no-default-features --lib --bins \
    --test arm --test command --test daemon --test geometry --test model --test programs --test config --test sim
cargo test --locked --no-default-features --doc
camera_vm=$(cargo test --locked --no-default-features --test camera_vm --no-run --message-format=json \
    | .venv/bin/python -c 'import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m["target"]["name"] == "camera_vm" and m.get("executable"):
        print(m["executable"])')
[ -x "$camera_vm" ] || { echo "the camera_vm test binary was not built" >&2; exit 1; }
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
echo "== python: generator, reference, exporter, Triton; beside them the QEMU V4L2 capture test"
vm_log=$(mktemp)
"$camera_vm" >"$vm_log" 2>&1 &
vm_pid=$!
py_rc=0
.venv/bin/python -m pytest -q models/tests || py_rc=$?
vm_rc=0
wait "$vm_pid" || vm_rc=$?
echo "== the QEMU V4L2 capture test (cargo test --no-default-features --test camera_vm), run beside the Python tests"
cat "$vm_log"
rm -f "$vm_log"
if [ "$py_rc" -ne 0 ] || [ "$vm_rc" -ne 0 ]; then
    echo "python tests exit $py_rc, camera_vm exit $vm_rc" >&2
    exit 1
fi
