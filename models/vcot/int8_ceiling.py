#!/usr/bin/env python3
"""How much faster can an int8 package be than its fp32 one, on this CPU? An upper bound, measured.

`--quantize int8` replaces the Linear layers, and nothing else, with dynamic-int8 ones. So the
whole query can gain at most what Amdahl allows:

    speed-up <= 1 / ((1 - f) + f / r)

f: the share of an fp32 query spent in Linear layers, profiled through the package's own
TorchScript modules (what the Rust runtime calls; runner.py's TorchScriptRunner drives them).
r: how much faster dynamic-int8 Linear is than fp32 Linear at those layers' own shapes, each
weighted by its time in the query, timed here with the engine an int8 export would pick.

Also timed, to show what the CPU itself allows: a compute-bound shape (1024 x 2304 -> 2304, the
released model's prefill) and a memory-bound one (one token through a 2304 -> 9216 MLP
projection, a decode step), where int8 reads a quarter of the bytes.

    models/int8_ceiling.py --package target/bench/small-mlp-fp32 [--linear-share F] [--json]

Python drives the package here, and its graspd operators (GELU, RMSNorm, rope) are ATen's
arithmetic, slower than the Rust binary's own kernels: the Rust query spends less time outside
the Linear layers, so its f is higher. `--linear-share F` takes the Rust runtime's f, as
`cargo bench --bench vcot -- PKG --profile N` measures it (libtorch's profiler around the Rust
query; scripts/bench-vcot.sh passes it), and bounds the Rust query with it too.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections import defaultdict
from pathlib import Path

import torch
from PIL import Image

from .common import INT8_DOT_FLAGS, resolve_quant_engine, set_quant_engine
from .reference import run_query
from .runner import TorchScriptRunner

def cpu_summary(cpuinfo: Path = Path("/proc/cpuinfo")) -> dict:
    model, flags = "unknown", set()
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and model == "unknown":
                model = value.strip()
            elif key.strip() == "flags" and not flags:
                flags = set(value.split())
    return {"model": model, "int8_dot": [f for f in INT8_DOT_FLAGS if f in flags],
            "avx512": "avx512bw" in flags, "avx2": "avx2" in flags}


def median_s(fn, iters: int) -> float:
    for _ in range(min(3, iters)):
        fn()
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def linear_pair(m: int, k: int, n: int, engine: str, iters: int) -> tuple[float, float]:
    """Median seconds of fp32 nn.Linear and its dynamic-int8 twin (same weights) on an m x k input."""
    set_quant_engine(engine)  # weights are packed for the engine current when quantized
    lin = torch.nn.Linear(k, n)
    q = torch.ao.quantization.quantize_dynamic(torch.nn.Sequential(lin), {torch.nn.Linear}, dtype=torch.qint8)
    x = torch.randn(m, k)
    with torch.no_grad():
        return median_s(lambda: lin(x), iters), median_s(lambda: q(x), iters)


def profile_query(package: Path, image: Image.Image, obj: str, queries: int):
    """(query seconds unprofiled, {(m, k, n): Linear seconds}) per query, through the package.

    The profiler's own cost per op inflates the Linear times less than the rest (fewer, larger
    ops), so Linear seconds over the unprofiled query time over-estimates f: the bound stays one."""
    from torch.profiler import ProfilerActivity, profile

    runner = TorchScriptRunner(package, keep_logits=False)
    if runner.manifest.get("quantization"):
        raise SystemExit(f"{package}: give the fp32 package (f is the fp32 query's Linear share)")
    for _ in range(2):  # warm: first calls of a TorchScript module optimise its graph
        run_query(runner, image, obj)
    total = median_s(lambda: run_query(runner, image, obj), queries)
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        for _ in range(queries):
            run_query(runner, image, obj)
    by_shape: dict[tuple[int, int, int], float] = defaultdict(float)
    for ev in prof.key_averages(group_by_input_shape=True):
        if ev.key != "aten::linear":
            continue
        # aten::linear(input, weight, bias); some events list one more tensor first.
        x, w = ev.input_shapes[-3], ev.input_shapes[-2]
        m = 1
        for d in x[:-1]:
            m *= d
        by_shape[(m, w[1], w[0])] += ev.cpu_time_total / 1e6 / queries  # inclusive: the GEMM and its bias
    return total, dict(by_shape)


def amdahl(f: float, r: float) -> float:
    """The whole query's speed-up when a share f of it runs r times faster (r = inf: free)."""
    rest = (1.0 - f) + f / r
    return 1.0 / rest if rest > 0.0 else float("inf")


def measure(package: Path, image: Image.Image, obj: str, queries: int = 5, iters: int = 30,
            rust_share: float | None = None) -> dict:
    query_s, by_shape = profile_query(package, image, obj, queries)
    linear_s = sum(by_shape.values())
    f = min(1.0, linear_s / query_s)
    engine = resolve_quant_engine(None, "int8")  # what `export.py --quantize int8` picks on this CPU
    fp32_s = int8_s = 0.0
    shapes = []
    for (m, k, n), share_s in sorted(by_shape.items(), key=lambda kv: -kv[1]):
        a, b = linear_pair(m, k, n, engine, iters)
        # Weight each shape by its time in the query, so r is the ratio over the query's Linear time.
        fp32_s += share_s
        int8_s += share_s * b / a
        shapes.append({"m": m, "k": k, "n": n, "query_ms": share_s * 1e3, "int8_speedup": a / b})
    r = fp32_s / int8_s
    refs = {}
    for name, (m, k, n) in {"compute_bound_1024x2304x2304": (1024, 2304, 2304),
                            "memory_bound_1x2304x9216": (1, 2304, 9216)}.items():
        a, b = linear_pair(m, k, n, engine, max(3, iters // 6))
        refs[name] = a / b
    free = float("inf")
    return {"cpu": cpu_summary(), "engine": engine, "threads": torch.get_num_threads(),
            "query_ms": query_s * 1e3, "linear_ms": linear_s * 1e3, "linear_share": f,
            "int8_linear_speedup": r, "bound": amdahl(f, r), "bound_free_linear": amdahl(f, free),
            "rust_linear_share": rust_share,
            "rust_bound": None if rust_share is None else amdahl(rust_share, r),
            "rust_bound_free_linear": None if rust_share is None else amdahl(rust_share, free),
            "reference_shapes_int8_speedup": refs, "shapes": shapes}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--package", type=Path, required=True, help="an fp32 model package")
    ap.add_argument("--image", type=Path, default=Path(__file__).resolve().parents[2] / "firmware_config/recorded/frame_000.png")
    ap.add_argument("--object", default="cup")
    ap.add_argument("--queries", type=int, default=5, help="timed, then profiled queries")
    ap.add_argument("--iters", type=int, default=30, help="timed calls per Linear shape (median)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--linear-share", type=float, help="the Rust runtime's f (the vcot bench's --profile line)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.linear_share is not None and not 0.0 <= args.linear_share < 1.0:
        ap.error(f"--linear-share {args.linear_share}: a share of the query, in [0, 1)")
    torch.set_num_threads(args.threads)
    image = Image.open(args.image)
    image.load()
    res = measure(args.package, image, args.object, args.queries, args.iters, args.linear_share)
    if args.json:
        print(json.dumps(res))
        return
    cpu, f, refs = res["cpu"], res["linear_share"], res["reference_shapes_int8_speedup"]
    print(f"CPU: {cpu['model']}; int8 dot-product instructions: {', '.join(cpu['int8_dot']) or 'none'}; "
          f"engine {res['engine']}, {res['threads']} thread(s)")
    print(f"fp32 query (Python driving {args.package}): {res['query_ms']:.1f} ms, of which Linear layers "
          f"{res['linear_ms']:.1f} ms: f = {f:.2f}")
    for s in res["shapes"][:8]:
        print(f"  {s['m']:5d} x {s['k']:5d} -> {s['n']:6d}: {s['query_ms']:6.2f} ms of the query, int8 {s['int8_speedup']:.2f}x")
    print(f"int8 Linear over fp32 at these shapes, time-weighted: r = {res['int8_linear_speedup']:.2f}x")
    print(f"  compute-bound 1024 x 2304 -> 2304: {refs['compute_bound_1024x2304x2304']:.2f}x; "
          f"memory-bound 1 x 2304 -> 9216: {refs['memory_bound_1x2304x9216']:.2f}x")
    print(f"bound on the int8 package's speed-up over fp32 (Python driving it): {res['bound']:.2f}x "
          f"(if int8 Linear layers were free: {res['bound_free_linear']:.2f}x)")
    if res["rust_linear_share"] is not None:
        print(f"bound for the Rust runtime, f = {res['rust_linear_share']:.2f}: {res['rust_bound']:.2f}x "
              f"(if int8 Linear layers were free: {res['rust_bound_free_linear']:.2f}x)")


if __name__ == "__main__":
    main()
