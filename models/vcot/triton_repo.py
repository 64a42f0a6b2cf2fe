"""A Triton Inference Server model repository serving one graspd model package (Python backend).

    models/triton_repo.py --package target/models/sees-fast-fp32 --out target/triton/repo \
        [--name graspd_vcot] [--kind cpu|gpu] [--count 1] [--threads 2] [--max-batch 8] \
        [--batching on|off] [--queue-delay-us 1000]

writes REPO/NAME/config.pbtxt and REPO/NAME/1/{model.py, package/, vcot/, kernels/}: everything
the model needs (the repository is self-contained, for Triton's own container too; there torch,
tokenizers, numpy<2 and PIL must be installed for its Python). The model (vcot/triton_model.py):
inputs IMAGE u8[W, W, 3] (the working image the client made, reference.working_image's),
OBJECT bytes[1], PACKAGE_ID bytes[1] (refused unless it is this package's id); output ANSWER
bytes[1], one UTF-8 JSON object:

  {"package_id", "head": "lm"|"mlp", "detect_ids": [int], "bbox": [x1,y1,x2,y2]|null,
   "crop": [l,t,r,b]|null, "actions": [float] (mlp; lm: []), "grasp_ids": [int] (lm; mlp: []),
   "grasp": {"x","y","w","h","theta_deg"}|null, "error": null|{"kind": "box_decode"|"bad_output",
   "message"}, "timings_ms": {"encode_image","detect","encode_crop","grasp","total"}}

The package id is the first 16 hex digits of the sha256 of the package's manifest.json bytes
(`package_id`); graspd computes the same and sends it with every request.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
from pathlib import Path

from . import kernels

HERE = Path(__file__).resolve().parent
# The modules the Triton model imports (vcot/serve.py's closure), copied beside it.
VCOT_MODULES = ("__init__.py", "common.py", "runner.py", "reference.py", "serve.py", "kernels.py")
MANIFEST = "manifest.json"


def package_id(pkg: Path) -> str:
    """sha256(bytes of PKG/manifest.json), first 16 hex digits."""
    return hashlib.sha256((Path(pkg) / MANIFEST).read_bytes()).hexdigest()[:16]


def _q(s: str) -> str:
    return json.dumps(str(s))  # a protobuf text-format string literal (ASCII: names, ids, numbers)


def config_pbtxt(name: str, width: int, params: dict[str, str], kind: str = "cpu", count: int = 1,
                 max_batch: int = 8, batching: bool = True, queue_delay_us: int = 1000) -> str:
    lines = [f"name: {_q(name)}", 'backend: "python"', f"max_batch_size: {max_batch}"]
    if batching:
        lines.append(f"dynamic_batching {{ max_queue_delay_microseconds: {queue_delay_us} }}")
    lines += [
        "input [",
        f'  {{ name: "IMAGE" data_type: TYPE_UINT8 dims: [ {width}, {width}, 3 ] }},',
        '  { name: "OBJECT" data_type: TYPE_STRING dims: [ 1 ] },',
        '  { name: "PACKAGE_ID" data_type: TYPE_STRING dims: [ 1 ] }',
        "]",
        "output [",
        '  { name: "ANSWER" data_type: TYPE_STRING dims: [ 1 ] }',
        "]",
        f"instance_group [ {{ count: {count} kind: {'KIND_GPU' if kind == 'gpu' else 'KIND_CPU'} }} ]",
    ]
    for k, v in params.items():
        lines.append(f"parameters: {{ key: {_q(k)} value: {{ string_value: {_q(v)} }} }}")
    return "\n".join(lines) + "\n"


def _link_or_copy(src: Path, dst: Path) -> None:
    if dst.exists() or dst.is_symlink():
        dst.unlink()
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _link_tree(src: Path, dst: Path) -> None:
    dst.mkdir(parents=True, exist_ok=True)
    for p in sorted(src.iterdir()):
        if p.is_dir():
            _link_tree(p, dst / p.name)
        else:
            _link_or_copy(p, dst / p.name)


def write_repo(pkg: Path, out: Path, name: str = "graspd_vcot", kind: str = "cpu", count: int = 1, threads: int = 2,
               max_batch: int = 8, batching: bool = True, queue_delay_us: int = 1000,
               kernels_cache: Path | None = None) -> dict:
    """Write out/name/ from package pkg. Returns {"package_id", "model_dir", "head", "working_size"}."""
    pkg, out = Path(pkg), Path(out)
    mf = json.loads((pkg / MANIFEST).read_text())
    pid = package_id(pkg)
    width = int(mf["working_size"])
    mdir = out / name
    vdir = mdir / "1"
    if mdir.exists():
        shutil.rmtree(mdir)
    (vdir / "vcot").mkdir(parents=True)
    params = {"graspd_package_id": pid, "graspd_head": mf["head"], "graspd_working_size": str(width),
              "graspd_threads": str(threads), "graspd_package_name": pkg.resolve().name,
              # The whole manifest: graspd decodes the answer's tokens with the package's own ids and sizes.
              "graspd_manifest": json.dumps(mf, separators=(",", ":"))}
    (mdir / "config.pbtxt").write_text(config_pbtxt(name, width, params, kind, count, max_batch, batching, queue_delay_us))
    shutil.copy2(HERE / "triton_model.py", vdir / "model.py")
    for m in VCOT_MODULES:
        shutil.copy2(HERE / m, vdir / "vcot" / m)
    _link_tree(pkg, vdir / "package")
    # The kernels: built once per torch and source (target/kernels by default), copied in.
    src = kernels.find_source(HERE)
    kdir = vdir / "kernels"
    kdir.mkdir()
    shutil.copy2(src, kdir / "kernels.cpp")
    cache = kernels_cache or src.parents[2] / "target" / "kernels"
    lib = kernels.build_kernels(cache, src)
    shutil.copy2(lib, kdir / kernels.LIB_NAME)
    shutil.copy2(cache / kernels.STAMP_NAME, kdir / kernels.STAMP_NAME)
    return {"package_id": pid, "model_dir": str(mdir), "head": mf["head"], "working_size": width}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Write a Triton model repository serving a graspd model package.")
    ap.add_argument("--package", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True, help="the model repository (other models in it are kept)")
    ap.add_argument("--name", default="graspd_vcot")
    ap.add_argument("--kind", choices=("cpu", "gpu"), default="cpu")
    ap.add_argument("--count", type=int, default=1, help="model instances")
    ap.add_argument("--threads", type=int, default=2, help="torch threads per instance")
    ap.add_argument("--max-batch", type=int, default=8)
    ap.add_argument("--batching", choices=("on", "off"), default="on")
    ap.add_argument("--queue-delay-us", type=int, default=1000)
    ap.add_argument("--host", default="HOST", help="shown in the graspd config lines")
    a = ap.parse_args(argv)
    if not (a.package / MANIFEST).is_file():
        raise SystemExit(f"{a.package}: no {MANIFEST} (not a model package)")
    r = write_repo(a.package, a.out, a.name, a.kind, a.count, a.threads, a.max_batch, a.batching == "on",
                   a.queue_delay_us)
    print(f"package id {r['package_id']} ({a.package}) -> {r['model_dir']}", file=sys.stderr)
    print(r["package_id"])
    print("# graspd config:")
    print('[model]\nbackend = "remote"\n\n[model.remote]')
    print(f'url = "grpc://{a.host}:8001"\nmodel_name = "{a.name}"\npackage_id = "{r["package_id"]}"')


if __name__ == "__main__":
    main()
