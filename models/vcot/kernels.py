"""graspd's own C++ operators (src/model/kernels.cpp) for Python processes.

The Rust runtime compiles kernels.cpp into its binary and registers graspd::gelu_tanh,
graspd::rms_norm and graspd::rope from it (fast CPU kernels, ATen's for every other device).
common.py, when nothing registered them first, defines the same schemas with ATen's ops written in
Python: exact, but per call a Python frame and 7-8 ATen ops, which makes a Python query ~2x the
runtime's. `build_kernels` compiles the same file into a shared library against the installed
torch (build.rs's flags) and `load_kernels` registers its operators in this process, so a Python
server runs the runtime's arithmetic. Load it BEFORE importing `vcot.common` (its registration
then skips):

    from vcot.kernels import build_kernels, load_kernels
    load_kernels(build_kernels(Path("target/kernels")))
    from vcot.runner import TorchScriptRunner
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

OPS = ("graspd::gelu_tanh", "graspd::rms_norm", "graspd::rope")
LIB_NAME = "libgraspd_kernels.so"
STAMP_NAME = "libgraspd_kernels.stamp.json"
SOURCE_REL = Path("src/model/kernels.cpp")


def find_source(start: Path | None = None) -> Path:
    """src/model/kernels.cpp of the repository this file sits in (or above `start`)."""
    here = (start or Path(__file__)).resolve()
    for d in [here, *here.parents]:
        if (d / SOURCE_REL).is_file():
            return d / SOURCE_REL
    raise FileNotFoundError(f"no {SOURCE_REL} above {here}: pass source= explicitly")


def _torch_dirs() -> tuple[str, Path]:
    import torch  # the torch these kernels are built for (its headers, its libraries)

    root = Path(torch.__file__).parent
    return torch.__version__, root


def _stamp(source: Path) -> dict:
    version, root = _torch_dirs()
    return {"torch": version, "source_sha256": hashlib.sha256(source.read_bytes()).hexdigest(),
            "torch_dir": str(root)}


def compile_command(source: Path, out: Path, torch_root: Path, cxx: str = "g++") -> list[str]:
    """build.rs's flags (c++20, -O3, no FMA contraction, the C++11 ABI), as a shared library."""
    lib = torch_root / "lib"
    return [cxx, "-std=c++20", "-O3", "-ffp-contract=off", "-D_GLIBCXX_USE_CXX11_ABI=1", "-shared", "-fPIC",
            "-w", "-I", str(torch_root / "include"), "-I", str(torch_root / "include/torch/csrc/api/include"),
            str(source), "-o", str(out), f"-L{lib}", "-ltorch", "-ltorch_cpu", "-lc10", f"-Wl,-rpath,{lib}"]


def stamp_matches(out_dir: Path, source: Path | None = None) -> bool:
    """Whether out_dir holds a library built from this source for this torch."""
    out_dir = Path(out_dir)
    lib, stamp = out_dir / LIB_NAME, out_dir / STAMP_NAME
    if not (lib.is_file() and stamp.is_file()):
        return False
    try:
        have = json.loads(stamp.read_text())
    except (OSError, ValueError):
        return False
    want = _stamp(Path(source) if source else out_dir / "kernels.cpp" if (out_dir / "kernels.cpp").is_file()
                  else find_source())
    return have.get("torch") == want["torch"] and have.get("source_sha256") == want["source_sha256"]


def build_kernels(out_dir: Path, source: Path | None = None, cxx: str | None = None, force: bool = False) -> Path:
    """Compile kernels.cpp into out_dir/libgraspd_kernels.so (reused while its stamp, torch's
    version and the source's sha256, matches). Returns the library's path."""
    source = Path(source) if source else find_source()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    lib, stamp_path = out_dir / LIB_NAME, out_dir / STAMP_NAME
    stamp = _stamp(source)
    if not force and lib.is_file() and stamp_path.is_file():
        try:
            have = json.loads(stamp_path.read_text())
        except ValueError:
            have = {}
        if have.get("torch") == stamp["torch"] and have.get("source_sha256") == stamp["source_sha256"]:
            return lib
    cxx = cxx or os.environ.get("CXX") or "g++"
    if shutil.which(cxx) is None:
        raise RuntimeError(f"building graspd's kernels needs a C++ compiler: {cxx!r} is not on PATH "
                           "(apt-get install g++, or set CXX)")
    _, root = _torch_dirs()
    # Written beside, then renamed: a process that has the old library loaded keeps its mapping.
    fd, tmp = tempfile.mkstemp(prefix=".kernels-", suffix=".so", dir=out_dir)
    os.close(fd)
    cmd = compile_command(source, Path(tmp), root, cxx)
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        os.unlink(tmp)
        raise RuntimeError(f"compiling {source} failed ({' '.join(cmd)}):\n{r.stderr[-4000:]}")
    os.chmod(tmp, 0o755)
    os.replace(tmp, lib)
    stamp_path.write_text(json.dumps(stamp, indent=1) + "\n")
    return lib


_LOADED: dict[str, ctypes.CDLL] = {}


def load_kernels(path: Path) -> ctypes.CDLL:
    """Load the library (RTLD_GLOBAL, after torch) and register its operators; every one of OPS
    must then be in torch's dispatcher. Call it before importing vcot.common."""
    import torch  # libtorch first: the library links it

    path = Path(path).resolve()
    if str(path) in _LOADED:
        return _LOADED[str(path)]
    if "vcot.common" in sys.modules or any(m.endswith(".common") and m.startswith("vcot") for m in sys.modules):
        # common.py already defined the ops (its ATen fallbacks): a second DEF would fail
        if not _registered_by_us():
            raise RuntimeError("vcot.common was imported before load_kernels: its Python registration of the "
                               "graspd ops now owns them; load the kernels first")
    try:
        lib = ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
    except OSError as e:
        raise RuntimeError(f"loading graspd's kernels {path}: {e} (rebuild with vcot.kernels.build_kernels)") from e
    lib.graspd_has_op.argtypes = [ctypes.c_char_p]
    lib.graspd_has_op.restype = ctypes.c_int
    lib.graspd_fast_kernel_calls.argtypes = [ctypes.c_char_p]
    lib.graspd_fast_kernel_calls.restype = ctypes.c_int64
    lib.graspd_use_fast_kernels.argtypes = [ctypes.c_int]
    missing = [op for op in OPS if lib.graspd_has_op(op.encode()) != 1]
    if missing:
        raise RuntimeError(f"{path} does not register {', '.join(missing)} (was it built from src/model/kernels.cpp "
                           "for this torch? rebuild with vcot.kernels.build_kernels(..., force=True))")
    for op in OPS:
        ns, name = op.split("::")
        if not hasattr(getattr(torch.ops, ns), name):
            raise RuntimeError(f"{op} is registered in libtorch's dispatcher but torch.ops does not see it")
    _LOADED[str(path)] = lib
    return lib


def _registered_by_us() -> bool:
    return bool(_LOADED)


def fast_kernel_calls(lib: ctypes.CDLL, op: str) -> int:
    """Calls of `op` that ran the C++ CPU kernel so far (kernels.cpp's counters)."""
    return int(lib.graspd_fast_kernel_calls(op.encode()))


def ensure_kernels(out_dir: Path | None = None, source: Path | None = None) -> ctypes.CDLL:
    """build_kernels + load_kernels, into target/kernels of the repository by default."""
    if out_dir is None:
        out_dir = find_source().parents[2] / "target" / "kernels"
    return load_kernels(build_kernels(out_dir, source))


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=None, help="output folder (default target/kernels)")
    ap.add_argument("--source", type=Path, default=None)
    ap.add_argument("--force", action="store_true")
    a = ap.parse_args()
    out = a.out or find_source().parents[2] / "target" / "kernels"
    lib = build_kernels(out, a.source, force=a.force)
    load_kernels(lib)
    print(lib)


if __name__ == "__main__":
    main()
