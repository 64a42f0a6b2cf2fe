#!/usr/bin/env bash
# A real Triton Inference Server for the remote backend's tests (see README, "Serving the model from a GPU server"):
# the `tritonserver` binary of PyPI's nvidia-pytriton 0.7.0 wheel (Triton 2.51.0, Python backend
# only), run CPU-only on plain model repositories (models/triton_repo.py, tests/triton/).
#   target/triton/server/   the wheel's pytriton/tritonserver/ (bin/, lib/, backends/python/ + 3.11 stub)
#   target/triton/venv/     the Python the backend's stub runs: same python3 as .venv, numpy<2 of its
#                           own (numpy 2 crashes the stub on BYTES inputs), .venv's site-packages
#                           appended by a .pth (torch, tokenizers, PIL)
# Idempotent; a second run only checks. Needs network to PyPI the first time.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
T=target/triton
WHEEL_VERSION=0.7.0
PY=.venv/bin/python
[ -x "$PY" ] || { echo "setup-triton: $PY missing: run scripts/setup.sh first" >&2; exit 1; }

mkdir -p "$T"
if [ ! -x "$T/server/bin/tritonserver" ] || [ ! -x "$T/server/backends/python/triton_python_backend_stub" ] \
  || [ "$(cat "$T/server/.version" 2>/dev/null)" != "$WHEEL_VERSION" ]; then
  echo "setup-triton: fetching nvidia-pytriton==$WHEEL_VERSION (tritonserver)" >&2
  mkdir -p "$T/wheel"
  whl=$(ls "$T"/wheel/nvidia_pytriton-"$WHEEL_VERSION"-*.whl 2>/dev/null | head -n1 || true)
  if [ -z "$whl" ]; then
    "$PY" -m pip download --quiet "nvidia-pytriton==$WHEEL_VERSION" --no-deps --only-binary=:all: \
      --platform manylinux_2_35_x86_64 --python-version 3.11 -d "$T/wheel" \
      || pip download --quiet "nvidia-pytriton==$WHEEL_VERSION" --no-deps -d "$T/wheel"
    whl=$(ls "$T"/wheel/nvidia_pytriton-"$WHEEL_VERSION"-*.whl | head -n1)
  fi
  rm -rf "$T/server.tmp" && mkdir -p "$T/server.tmp"
  # only pytriton/tritonserver/ (and the libs it links, nvidia_pytriton.libs/)
  "$PY" - "$whl" "$T/server.tmp" <<'PYEOF'
import os, stat, sys, zipfile
whl, out = sys.argv[1], sys.argv[2]
with zipfile.ZipFile(whl) as z:
    for info in z.infolist():
        n = info.filename
        for prefix, dest in (("pytriton/tritonserver/", ""), ("nvidia_pytriton.libs/", "wheel_libs/")):
            if n.startswith(prefix) and not n.endswith("/"):
                target = os.path.join(out, dest + n[len(prefix):])
                os.makedirs(os.path.dirname(target), exist_ok=True)
                with z.open(info) as src, open(target, "wb") as dst:
                    dst.write(src.read())
                mode = (info.external_attr >> 16) & 0o777
                os.chmod(target, mode or 0o644)
PYEOF
  stub="$T/server.tmp/python_backend_stubs/3.11/triton_python_backend_stub"
  [ -f "$stub" ] || { echo "setup-triton: no Python 3.11 stub in $whl" >&2; exit 1; }
  cp "$stub" "$T/server.tmp/backends/python/triton_python_backend_stub"
  chmod +x "$T/server.tmp/bin/tritonserver" "$T/server.tmp/backends/python/triton_python_backend_stub"
  rm -rf "$T/server.tmp/python_backend_stubs"  # the other Pythons' stubs (3.8-3.13)
  echo "$WHEEL_VERSION" >"$T/server.tmp/.version"
  rm -rf "$T/server" && mv "$T/server.tmp" "$T/server"
fi

# The stub's Python: the same interpreter as .venv, numpy<2 first, then .venv's packages.
base=$("$PY" -c 'import sys; print(sys._base_executable)')
if [ ! -x "$T/venv/bin/python" ] || ! "$T/venv/bin/python" -c 'import numpy, sys; sys.exit(numpy.__version__[0] != "1")' 2>/dev/null; then
  echo "setup-triton: making $T/venv (numpy<2)" >&2
  rm -rf "$T/venv"
  "$base" -m venv "$T/venv"
  if command -v uv >/dev/null 2>&1; then
    uv pip install --quiet --python "$T/venv/bin/python" "numpy<2"
  else
    "$T/venv/bin/python" -m pip install --quiet "numpy<2"
  fi
fi
site=$("$T/venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
main_site=$("$PY" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
want="import sys; sys.path.append('$main_site')"
[ "$(cat "$site/graspd_main_venv.pth" 2>/dev/null)" = "$want" ] || echo "$want" >"$site/graspd_main_venv.pth"

v=$("$T/venv/bin/python" -c 'import numpy, torch, tokenizers, PIL; print(numpy.__version__)')
case "$v" in
  1.*) ;;
  *) echo "setup-triton: $T/venv imports numpy $v, not 1.x" >&2; exit 1 ;;
esac
echo "setup-triton: ok ($T/server/bin/tritonserver, stub numpy $v)" >&2
