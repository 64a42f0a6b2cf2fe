#!/usr/bin/env python3
"""Python query latency of a model package: TorchScriptRunner(keep_logits=False) + reference.run_query
(or the server's fast path), with graspd's C++ kernels or common.py's ATen ones.

  OMP_NUM_THREADS=2 .venv/bin/python models/bench_python_query.py --package target/models/sees-fast-fp32 \
      --kernels cpp|aten --path reference|fast [--n 30]
"""
import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

ap = argparse.ArgumentParser()
ap.add_argument("--package", type=Path, required=True)
ap.add_argument("--image", type=Path, default=Path("firmware_config/recorded-sim/frame_000.png"))
ap.add_argument("--object", default="cup")
ap.add_argument("--kernels", choices=("cpp", "aten"), default="cpp")
ap.add_argument("--path", choices=("reference", "fast"), default="fast")
ap.add_argument("--optimize", action="store_true", help="leave the graph executor's optimization on")
ap.add_argument("--n", type=int, default=30)
a = ap.parse_args()

import torch

torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
if not a.optimize:
    torch._C._set_graph_executor_optimize(False)
if a.kernels == "cpp":
    from vcot.kernels import ensure_kernels
    ensure_kernels(Path.cwd() / "target/kernels", Path.cwd() / "src/model/kernels.cpp")
from PIL import Image

from vcot import reference
from vcot.runner import TorchScriptRunner

runner = TorchScriptRunner(a.package, keep_logits=False)
img = Image.open(a.image)
img.load()
W = reference.working_image(img)
if a.path == "fast":
    from vcot.serve import FastQuery
    fq = FastQuery(runner)
    arr = __import__("numpy").asarray(W, dtype="uint8")
    run = lambda: fq.run(arr, a.object)  # noqa: E731
else:
    run = lambda: reference.run_query(runner, img, a.object)  # noqa: E731
for _ in range(3):
    res = run()
ts, cpu = [], []
for _ in range(a.n):
    t0, c0 = time.perf_counter(), time.process_time()
    res = run()
    ts.append((time.perf_counter() - t0) * 1e3)
    cpu.append((time.process_time() - c0) * 1e3)
ts.sort()
out = res if isinstance(res, dict) else {"detect_ids": res.detect_token_ids, "bbox": res.bbox_px, "crop": res.crop_px,
                                         "grasp_ids": res.grasp_token_ids, "grasp": res.grasp}
print(json.dumps({"package": str(a.package), "kernels": a.kernels, "path": a.path, "p50_ms": round(statistics.median(ts), 2),
                  "p90_ms": round(ts[int(0.9 * len(ts)) - 1], 2),
                  "min_ms": round(ts[0], 2), "cpu_p50_ms": round(statistics.median(cpu), 2),
                  "detect_ids": out["detect_ids"], "bbox": out["bbox"], "crop": out["crop"],
                  "grasp_ids": out["grasp_ids"], "grasp": out["grasp"]}))
