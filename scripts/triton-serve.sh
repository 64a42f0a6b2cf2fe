#!/usr/bin/env bash
# Run the Triton Inference Server of scripts/setup-triton.sh in the foreground (a test kills it),
# bound to 127.0.0.1 only, on one or more model repositories (models/triton_repo.py, tests/triton/):
#   scripts/triton-serve.sh --repo DIR [--repo DIR2 ...] --grpc-port Q --http-port P [--log FILE] [-- EXTRA...]
# EXTRA goes to tritonserver as is (e.g. --log-verbose=1).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
T=$root/target/triton
repos=() grpc= http= log= extra=()
while [ $# -gt 0 ]; do
  case "$1" in
    --repo) repos+=("$(cd "$2" && pwd)"); shift 2 ;;
    --grpc-port) grpc=$2; shift 2 ;;
    --http-port) http=$2; shift 2 ;;
    --log) log=$2; shift 2 ;;
    --) shift; extra=("$@"); break ;;
    *) echo "triton-serve: unknown argument $1 (usage: --repo DIR [--repo DIR] --grpc-port Q --http-port P [--log FILE])" >&2; exit 2 ;;
  esac
done
[ ${#repos[@]} -gt 0 ] && [ -n "$grpc" ] && [ -n "$http" ] \
  || { echo "triton-serve: need --repo DIR, --grpc-port Q and --http-port P" >&2; exit 2; }
server=$T/server
if [ ! -x "$server/bin/tritonserver" ] || [ ! -x "$T/venv/bin/python" ]; then
  echo "triton-serve: no Triton in $T: run scripts/setup-triton.sh" >&2
  exit 1
fi
# The stub links libpython3.11.so.1.0: the venv interpreter's own (else the system's or the wheel's
# is found, and multiprocessing fails in the stub); the server links the wheel's bundled libraries.
libpy=$("$T/venv/bin/python" -c 'import sysconfig; print(sysconfig.get_config_var("LIBDIR"))')
export LD_LIBRARY_PATH="$libpy:$server/wheel_libs${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
# The stub's Python is the first python3 on PATH: the Triton venv (numpy<2; .venv's packages via a .pth).
export PATH="$T/venv/bin:$PATH"
unset PYTHONPATH PYTHONHOME
args=()
for r in "${repos[@]}"; do args+=("--model-repository=$r"); done
[ -n "$log" ] && args+=("--log-file=$log")
exec "$server/bin/tritonserver" "${args[@]}" --backend-directory="$server/backends" \
  --http-address=127.0.0.1 --grpc-address=127.0.0.1 --http-port="$http" --grpc-port="$grpc" \
  --allow-metrics=false --allow-gpu-metrics=false --exit-on-error=false --strict-readiness=false "${extra[@]}"
