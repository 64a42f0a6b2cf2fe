#!/usr/bin/env python3
"""GPU check: a release-shaped model exported for the GPU, against the HF reference there.

One run, no network, no Rust: write a random-weight checkpoint of a preset (default `full3b`,
PaliGemma2-3B-224's full shapes), export a model package on the device and dtype (export.py with
`--device cuda`), then run one VCoT query (a synthetic tabletop scene, object "cup") through

  (a) the package: TorchScriptRunner on the device, the package's TorchScript methods called as
      the Rust runtime calls them (graph-executor optimisation off, as src/model/torch/load.rs sets);
  (b) the HF reference: reference.HFRunner, transformers' own forward, same device and dtype;

and check that the detect tokens, box, crop and grasp are equal (export.compare). Then both are
timed: median and p90 of N queries after W warm-up queries, synchronised on CUDA. Prints a table,
writes OUT/gpu_check.json; exit 0: equal, 1: something differs, 2: the check could not run (the
JSON then says where it stopped).

Budget (full3b, bf16, one H100; see models/README.md): checkpoint ~1 min (random draws on one CPU
core, ~22 GB of RAM at the peak), export ~1-2 min, loads ~30 s, queries ~10-20 s; well under 10
minutes. `--budget-s` (default 480) shortens or skips the timing loops (HF's first) if the run
would overrun it, and says so.

The checkpoint has a separate random LM head (`--untied-head`): random tied embeddings repeat the
last token, so a box would rarely decode and turn 2 would never run (models/README.md). The first
scene seed whose reference query decodes (up to --scene-tries) is the one compared and timed.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import gc
import json
import os
import platform
import resource
import shutil
import sys
import threading
import time
import traceback
from pathlib import Path

import numpy as np
import torch

from .checkpoint import PRESETS, Preset, write_checkpoint
from .common import ActionHead, dtype_from_name
from .export import compare, export
from .reference import HFRunner, QueryResult, ReferenceOptions, decode_grasp_mlp, load_reference, run_query
from .runner import TorchScriptRunner
from .scene import tabletop_scene

OBJECT = "cup"
DEFAULT_PRESET = "full3b"


# --- progress -----------------------------------------------------------------------------------
class Progress:
    """Timestamped progress on stderr, and a heartbeat while a long phase prints nothing."""

    def __init__(self, heartbeat_s: float = 20.0) -> None:
        self.t0 = time.perf_counter()
        self.phase = "start"
        self.phase_t0 = self.t0
        self.last = self.t0
        self.durations: dict[str, float] = {}
        self.failed_in: str | None = None
        self._stop = threading.Event()
        self._beat = threading.Thread(target=self._heartbeat, args=(heartbeat_s,), daemon=True)
        self._beat.start()

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def log(self, msg: str) -> None:
        self.last = time.perf_counter()
        print(f"[{self.elapsed():6.1f}s] {msg}", file=sys.stderr, flush=True)

    @contextlib.contextmanager
    def step(self, name: str):
        self.phase, self.phase_t0 = name, time.perf_counter()
        self.log(f"{name} ...")
        try:
            yield
        except BaseException:
            self.failed_in = self.failed_in or name
            raise
        finally:
            d = time.perf_counter() - self.phase_t0
            self.durations[name] = round(d, 3)
            self.log(f"{name}: {d:.1f} s")
            self.phase = "between phases"

    def _heartbeat(self, period: float) -> None:
        while not self._stop.wait(period / 4):
            now = time.perf_counter()
            if now - self.last >= period:
                self.log(f"... still in {self.phase} ({now - self.phase_t0:.0f} s so far)")

    def close(self) -> None:
        self._stop.set()


# --- sizes, resources ---------------------------------------------------------------------------
def preset_params(p: Preset, head: str, untied: bool) -> int:
    """Parameters checkpoint.random_weights writes for this preset (without drawing them)."""
    rows = p.base_vocab + 1024 + 128 + 2  # <loc>, <seg>, <image>, <action>
    V = -(-rows // p.vocab_pad_multiple) * p.vocab_pad_multiple
    Dv, Fv, D, F, hd = p.vision_hidden, p.vision_inter, p.text_hidden, p.text_inter, p.head_dim
    ps = getattr(p, "patch_size", 14)  # SigLIP's 14 px unless the preset says otherwise
    vision = Dv * 3 * ps ** 2 + Dv + (224 // ps) ** 2 * Dv + 2 * Dv
    vision += p.vision_layers * (4 * Dv + 4 * (Dv * Dv + Dv) + 2 * Fv * Dv + Fv + Dv)
    text = V * D + D + p.text_layers * (2 * p.text_heads * hd * D + 2 * p.text_kv_heads * hd * D + 3 * F * D + 4 * D)
    n = vision + D * Dv + D + text + (V * D if untied else 0)
    if head == "mlp":
        with torch.device("meta"):
            n += sum(t.numel() for t in ActionHead(D, hidden_dim=p.head_hidden).parameters())
    return n


def _mem_available() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _dir_bytes(d: Path) -> int:
    return sum(f.stat().st_size for f in d.rglob("*") if f.is_file())


def _gb(n: float | None) -> str:
    if n is None:
        return "?"
    return next(f"{n / f:.1f} {u}" for f, u in ((1e9, "GB"), (1e6, "MB"), (1e3, "kB"), (1, "B")) if n >= f or f == 1)


def _count(n: int) -> str:
    return f"{n / 1e9:.2f} B" if n >= 1e9 else f"{n / 1e6:.2f} M"


def _try(f):
    try:
        return f()
    except Exception as e:  # noqa: BLE001: an environment detail must not stop the check
        return f"unavailable ({type(e).__name__})"


def preflight(n_params: int, dtype_bytes: int, out: Path, device: torch.device) -> dict:
    """Refuse before minutes of work if RAM, disk or GPU memory obviously cannot hold the run."""
    need_ram = int(n_params * (4 + dtype_bytes) * 1.1)  # fp32 draws + the cast copy, at once
    need_disk = int(n_params * dtype_bytes * 2.2)  # checkpoint + package
    need_gpu = int(n_params * dtype_bytes * 2.3)  # package + reference at once, plus activations
    have = {"ram_available": _mem_available(), "disk_free": shutil.disk_usage(out).free, "gpu_free": None}
    if device.type == "cuda":
        have["gpu_free"] = torch.cuda.mem_get_info(device)[0]
    problems = []
    for what, need, got in (("RAM", need_ram, have["ram_available"]), ("disk", need_disk, have["disk_free"]),
                            ("GPU memory", need_gpu, have["gpu_free"])):
        if got is not None and got < need:
            problems.append(f"{what}: about {_gb(need)} needed, {_gb(got)} available")
    return {"need": {"ram": need_ram, "disk": need_disk, "gpu": need_gpu}, "have": have, "problems": problems}


# --- the HF reference on a device ---------------------------------------------------------------
_FACTORIES = ("tensor", "as_tensor", "arange", "zeros", "ones", "full", "empty", "eye", "linspace")


@contextlib.contextmanager
def factories_on(device: torch.device):
    """torch.tensor/arange/zeros/... called without a device make their tensor on `device`, as
    under `with torch.device(device):`, but without that mode's Python hook on every other op
    (several microseconds each, a measurable share of an HF decode step)."""
    saved = {name: getattr(torch, name) for name in _FACTORIES}

    def on_device(f):
        @functools.wraps(f)
        def g(*args, **kwargs):
            if kwargs.get("device") is None:
                kwargs["device"] = device
            return f(*args, **kwargs)
        return g

    try:
        for name, f in saved.items():
            setattr(torch, name, on_device(f))
        yield
    finally:
        for name, f in saved.items():
            setattr(torch, name, f)


class DeviceHFRunner:
    """reference.HFRunner, unchanged, on another device: its modules moved there, the pixel values
    moved there, and the tensors its code makes (ids, positions, the attention bias) made there.
    mode "factories" (factories_on) or "context" (`with torch.device(...)`, the fallback)."""

    def __init__(self, base: HFRunner, device: torch.device, mode: str = "factories") -> None:
        self.base, self.device, self.mode = base, device, mode
        self.head, self.ids, self.tokenizer, self.mask = base.head, base.ids, base.tokenizer, base.mask
        m = base.m
        for mod in (m.vision, m.projector, m.lm, m.action_head):
            if mod is not None:
                mod.to(device)

    def _on(self):
        return factories_on(self.device) if self.mode == "factories" else self.device

    def encode_images(self, pixel_values: torch.Tensor) -> torch.Tensor:
        with self._on():
            return self.base.encode_images(pixel_values.to(self.device))

    def greedy(self, ids, feats, n_new, box_or_eos=False):
        with self._on():
            return self.base.greedy(ids, feats, n_new, box_or_eos)

    def actions(self, ids, feats):
        with self._on():
            return self.base.actions(ids, feats)


# --- queries ------------------------------------------------------------------------------------
def _summary(res: QueryResult) -> dict:
    d = res.to_json()
    for k in ("turn1_prompt_ids", "turn2_prompt_ids", "timings_ms"):
        d.pop(k, None)
    return d


def _same(a: QueryResult, b: QueryResult) -> bool:
    return (a.detect_token_ids, a.bbox_px, a.crop_px, a.grasp, a.grasp_token_ids, a.ok) == \
           (b.detect_token_ids, b.bbox_px, b.crop_px, b.grasp, b.grasp_token_ids, b.ok)


def timed_query(runner, image, sync) -> tuple[QueryResult, float]:
    sync()
    t = time.perf_counter()
    res = run_query(runner, image, OBJECT)
    sync()
    return res, (time.perf_counter() - t) * 1e3


def time_queries(runner, image, n: int, warmup: int, sync, expect: QueryResult,
                 left_s=lambda: float("inf"), per_query_s: float = 0.0) -> dict:
    """W warm-up queries, then up to n timed ones: as many as left_s() still has room for at the
    last warm-up's pace (per_query_s without warm-up). Fewer than min(n, 2): {"skipped": why}."""
    for _ in range(warmup):
        per_query_s = timed_query(runner, image, sync)[1] / 1e3
    fit = min(n, int(left_s() / max(per_query_s, 1e-6)))
    if fit < min(n, 2):
        return {"skipped": f"{n} queries of ~{per_query_s * 1e3:.0f} ms would overrun the budget "
                           f"({left_s():.0f} s left after {warmup} warm-up)"}
    n = fit
    totals, phases, same = [], {}, True
    for _ in range(n):
        res, ms = timed_query(runner, image, sync)
        totals.append(ms)
        same &= _same(res, expect)
        for k, v in res.timings_ms.items():
            phases.setdefault(k, []).append(v)
    t = np.asarray(totals)
    return {"n": n, "warmup": warmup, "median_ms": float(np.median(t)), "p90_ms": float(np.percentile(t, 90)),
            "min_ms": float(t.min()), "max_ms": float(t.max()),
            # run_query's own split (not synchronised: a phase may absorb the previous one's queued work)
            "phases_median_ms": {k: float(np.median(v)) for k, v in phases.items() if k != "total"},
            "same_result_every_query": bool(same)}


def _equal(rep: dict) -> bool:
    return all(v for k, v in rep.items() if k.endswith("_equal"))


# --- the check ----------------------------------------------------------------------------------
def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=sorted(PRESETS), default=DEFAULT_PRESET,
                    help=f"checkpoint preset (default {DEFAULT_PRESET}: PaliGemma2-3B-224's full shapes)")
    ap.add_argument("--device", choices=["cuda", "cpu"], default="cuda")
    ap.add_argument("--dtype", choices=["bf16", "fp32"], help="default: bf16 on cuda, fp32 on cpu")
    ap.add_argument("--head", choices=["mlp", "lm"], default="mlp")
    ap.add_argument("--queries", type=int, default=20, help="timed queries per runner (default 20)")
    ap.add_argument("--warmup", type=int, default=3, help="untimed queries first (default 3)")
    ap.add_argument("--out", type=Path, default=Path("target/gpu-check"),
                    help="folder for gpu_check.json (and, while it runs, the checkpoint and package)")
    ap.add_argument("--seed", type=int, default=0, help="checkpoint seed")
    ap.add_argument("--scene-tries", type=int, default=8,
                    help="scene seeds tried until the reference decodes a box (default 8)")
    ap.add_argument("--budget-s", type=float, default=480.0,
                    help="shorten or skip the timing loops to end within this many seconds (default 480)")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (default: torch's own)")
    ap.add_argument("--keep", action="store_true", help="keep the checkpoint and package (default: deleted)")
    args = ap.parse_args(argv)
    args.dtype = args.dtype or ("bf16" if args.device == "cuda" else "fp32")
    return args


def environment(device: torch.device) -> dict:
    import transformers

    env = {"torch": torch.__version__, "transformers": transformers.__version__, "python": platform.python_version(),
           "cpu_threads": torch.get_num_threads(), "cpu_count": os.cpu_count(), "device": str(device)}
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        env.update(device_name=props.name, capability=f"{props.major}.{props.minor}",
                   gpu_memory_bytes=props.total_memory, cuda=torch.version.cuda,
                   cudnn=_try(torch.backends.cudnn.version),
                   matmul_allow_tf32=_try(lambda: torch.backends.cuda.matmul.allow_tf32),
                   cudnn_allow_tf32=_try(lambda: torch.backends.cudnn.allow_tf32),
                   sdpa_flash=_try(torch.backends.cuda.flash_sdp_enabled),
                   sdpa_mem_efficient=_try(torch.backends.cuda.mem_efficient_sdp_enabled))
    else:
        env["device_name"] = platform.processor() or platform.machine()
    return env


def check(args: argparse.Namespace, report: dict, prog: Progress) -> int:
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: torch sees no CUDA device (torch.cuda.is_available() is False)")
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    ck, tok, pkg = out / "checkpoint", out / "checkpoint-tokenizer", out / "package"
    for d in (ck, tok, pkg):
        shutil.rmtree(d, ignore_errors=True)
    report["environment"] = env = environment(device)
    prog.log(f"{args.preset} ({args.head} head) on {device} ({env['device_name']}), {args.dtype}; "
             f"torch {env['torch']}, transformers {env['transformers']}; budget {args.budget_s:.0f} s")
    p = PRESETS[args.preset]
    n_params = preset_params(p, args.head, untied=True)
    dtype_bytes = 2 if args.dtype == "bf16" else 4
    report["params"] = n_params
    report["preflight"] = pf = preflight(n_params, dtype_bytes, out, device)
    prog.log(f"{_count(n_params)} parameters; need ~{_gb(pf['need']['ram'])} RAM, ~{_gb(pf['need']['disk'])} "
             f"disk, ~{_gb(pf['need']['gpu'])} GPU; have {_gb(pf['have']['ram_available'])}, "
             f"{_gb(pf['have']['disk_free'])}, {_gb(pf['have']['gpu_free'])}")
    if pf["problems"]:
        raise SystemExit("not enough resources: " + "; ".join(pf["problems"]))

    with prog.step("checkpoint"):
        # bf16 on disk as released (the draws are fp32, cast once); the loader casts as it reads.
        write_checkpoint(ck, args.preset, args.head, args.seed, demo=True, tokenizer_out=tok, untied_head=True,
                         dtype=args.dtype)
    report["checkpoint_bytes"] = _dir_bytes(ck)
    report["host_peak_rss_bytes_after_checkpoint"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

    with prog.step("export"):
        manifest = export(ck, pkg, args.dtype, device=args.device, head=args.head, tokenizer=tok)
    report["package_bytes"] = _dir_bytes(pkg)
    report["package_files"] = {f.name: f.stat().st_size for f in sorted(pkg.iterdir()) if f.is_file()}
    prog.log(f"package {_gb(report['package_bytes'])} ({', '.join(f'{k} {_gb(v)}' for k, v in report['package_files'].items() if k.endswith('.pt'))})")
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()

    with prog.step("load package"):
        # As the runtime loads packages (src/model/torch/load.rs): no profiling executor, so no
        # fuser either (on CUDA it would fuse elementwise ops and round differently). Not during
        # the export: freezing needs it. main() restores it.
        torch._C._set_graph_executor_optimize(False)
        ts = TorchScriptRunner(pkg, keep_logits=False, device=device)
    with prog.step("load reference"):
        base = load_reference(ck, ReferenceOptions(mask=manifest["mask"], dtype=args.dtype, head=args.head,
                                                   tokenizer=tok))
        hf = DeviceHFRunner(base, device) if device.type != "cpu" else base
    report["hf_device_defaults"] = getattr(hf, "mode", None)

    with prog.step("parity"):
        ref, scene_seed, ref_ms = None, 0, 0.0
        for s in range(max(1, args.scene_tries)):
            image = tabletop_scene(seed=s)
            try:
                r, ref_ms = timed_query(hf, image, sync)
            except Exception as e:  # noqa: BLE001: a factory the patch misses; the torch.device mode catches all
                if not isinstance(hf, DeviceHFRunner) or hf.mode != "factories":
                    raise
                prog.log(f"reference on {device} with patched factories failed ({type(e).__name__}: {e}); "
                         "retrying under `with torch.device(...)` (slower per op)")
                hf.mode = report["hf_device_defaults"] = "context"
                r, ref_ms = timed_query(hf, image, sync)
            ref, scene_seed = r, s
            prog.log(f"scene seed {s}: reference {'decodes' if r.ok else 'fails'} "
                     f"({r.detect_token_ids} box {r.bbox_px}{'' if r.ok else ': ' + str(r.error)}) {ref_ms:.0f} ms")
            if r.ok:
                break
        image = tabletop_scene(seed=scene_seed)
        image.save(out / "scene.png")
        got, ts_ms = timed_query(ts, image, sync)
        rep = compare(ref, got)
        equal = _equal(rep)
        report.update(scene_seed=scene_seed, object=OBJECT, query_ok=ref.ok, equal=equal, compare=rep,
                      reference_result=_summary(ref), package_result=_summary(got))
        if not ref.ok:
            report.setdefault("notes", []).append(
                f"no scene seed in 0..{args.scene_tries - 1} decoded a valid box on the reference: the query "
                "stops after turn 1, so only the detect tokens (and the failure) are compared and timed")
        prog.log(f"package: {got.detect_token_ids} box {got.bbox_px} grasp {got.grasp} {ts_ms:.0f} ms -> "
                 + ("EQUAL" if equal else "DIFFERENT: " + json.dumps(rep)))
        # Diagnostics: none changes the verdict, and none may stop the check.
        diag: dict = {}

        def diagnose(name: str, f) -> None:
            try:
                diag[name] = f()
            except Exception as e:  # noqa: BLE001
                diag[name] = {"error": f"{type(e).__name__}: {e}"}

        def with_logits() -> dict:
            ts.keep_logits = True  # the full head every step too, as the parity tests run it
            try:  # an AssertionError here: forward's argmax is not next_token's token
                return compare(ref, run_query(ts, image, OBJECT))
            finally:
                ts.keep_logits = False

        diagnose("with_logits", with_logits)
        if ref.head == "mlp" and ref.actions is not None and got.actions is not None:
            # HFRunner returns the actions as f32; the package decodes in its own dtype.
            diagnose("grasp_equal_if_reference_decodes_in_package_dtype",
                     lambda: decode_grasp_mlp(ref.tensors["actions"].to(dtype_from_name(args.dtype))) == got.grasp)
        if not equal and device.type == "cuda":
            # The package's *_visible methods pass no mask (SDPA may pick flash attention), HF an
            # all-zero one (memory-efficient): the same question without flash.
            def without_flash() -> dict:
                from torch.nn.attention import SDPBackend, sdpa_kernel

                with sdpa_kernel([SDPBackend.EFFICIENT_ATTENTION, SDPBackend.MATH]):
                    return compare(run_query(hf, image, OBJECT), run_query(ts, image, OBJECT))

            diagnose("without_flash_attention", without_flash)
        report["diagnostics"] = diag
        for k, v in diag.items():
            prog.log(f"diagnostic {k}: {json.dumps(v)}")

    lat: dict = {}
    report["latency"] = lat

    def left_s() -> float:
        return args.budget_s - prog.elapsed() - 15.0  # 15 s for the report and the clean-up

    with prog.step("timing"):
        # The package first: it is what the check is for; the reference gets what is left.
        for name, runner, per_q, expect in (("package", ts, ts_ms / 1e3, got), ("reference", hf, ref_ms / 1e3, ref)):
            if args.warmup * per_q + min(args.queries, 2) * per_q > left_s():
                lat[name] = {"skipped": f"{args.warmup} warm-up + {args.queries} queries of ~{per_q * 1e3:.0f} ms "
                                        f"would overrun --budget-s {args.budget_s:.0f} ({left_s():.0f} s left)"}
            else:
                prog.log(f"{name}: {args.warmup} warm-up + up to {args.queries} timed queries "
                         f"(~{per_q * (args.queries + args.warmup):.0f} s at the parity query's pace)")
                lat[name] = time_queries(runner, image, args.queries, args.warmup, sync, expect, left_s, per_q)
            if "skipped" in lat[name]:
                report.setdefault("notes", []).append(f"{name} timing skipped: {lat[name]['skipped']}")
                prog.log(f"{name}: timing skipped: {lat[name]['skipped']}")
                continue
            if lat[name]["n"] < args.queries:
                report.setdefault("notes", []).append(f"{name}: {lat[name]['n']} timed queries instead of "
                                                      f"{args.queries} (--budget-s {args.budget_s:.0f})")
            prog.log(f"{name}: median {lat[name]['median_ms']:.1f} ms, p90 {lat[name]['p90_ms']:.1f} ms "
                     f"over {lat[name]['n']}")
    if "median_ms" in lat.get("package", {}) and "median_ms" in lat.get("reference", {}):
        report["package_over_reference"] = lat["package"]["median_ms"] / lat["reference"]["median_ms"]
    if device.type == "cuda":
        report["gpu_peak_allocated_bytes"] = torch.cuda.max_memory_allocated(device)
    report["host_peak_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    if not args.keep:
        for d in (ck, tok, pkg):
            shutil.rmtree(d, ignore_errors=True)
    return 0 if equal else 1


def print_table(r: dict) -> None:
    env = r.get("environment", {})
    lines = [f"graspd GPU check: {r['preset']} ({r['head']} head), {env.get('device', '?')} {r['dtype']} on "
             f"{env.get('device_name', '?')}, torch {env.get('torch', '?')}"]
    if "params" in r:
        lines.append(f"  {_count(r['params'])} parameters; checkpoint {_gb(r.get('checkpoint_bytes'))}, "
                     f"package {_gb(r.get('package_bytes'))}")
    lines.append("  phase                seconds")
    for k, v in r.get("phases_s", {}).items():
        lines.append(f"  {k:<20} {v:7.1f}")
    if "compare" in r:
        c = r["compare"]
        flags = ", ".join(f"{k[:-6]} {'equal' if v else 'DIFFERENT'}" for k, v in c.items() if k.endswith("_equal"))
        diffs = ", ".join(f"{k[13:]} {v:.3g}" for k, v in c.items() if k.startswith("max_abs_diff_"))
        lines.append(f"  parity (scene seed {r['scene_seed']}, {r['object']!r}, query ok={r['query_ok']}): {flags}")
        if diffs:
            lines.append(f"  max |package - reference|: {diffs}")
    if r.get("latency"):
        lines.append("  query latency        n   median ms   p90 ms")
        for k, v in r["latency"].items():
            if "skipped" in v:
                lines.append(f"  {k:<18} {v['skipped']}")
            else:
                lines.append(f"  {k:<18} {v['n']:3d}   {v['median_ms']:9.1f}   {v['p90_ms']:6.1f}")
        if "package_over_reference" in r:
            lines.append(f"  package / reference: {r['package_over_reference']:.2f}x")
    for n in r.get("notes", []):
        lines.append(f"  note: {n}")
    if r.get("error"):
        lines.append(f"  ERROR: {r['error'].strip().splitlines()[-1]}")
    lines.append(f"RESULT: {r['result']}  (JSON: {r['json']})")
    print("\n".join(lines), flush=True)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    threads = torch.get_num_threads()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    optimize = torch._C._get_graph_executor_optimize()  # check() turns it off after the export
    prog = Progress()
    report: dict = {"preset": args.preset, "head": args.head, "dtype": args.dtype, "device": args.device,
                    "queries": args.queries, "warmup": args.warmup, "budget_s": args.budget_s,
                    "graph_executor_optimize": False, "argv": sys.argv[1:] if argv is None else list(argv)}
    code = 2
    try:
        code = check(args, report, prog)
    except (Exception, SystemExit) as e:  # noqa: BLE001: the JSON says where it stopped
        report["error"] = traceback.format_exc() if isinstance(e, Exception) else str(e.code)
        report["failed_in"] = prog.failed_in or "set-up"
        prog.log(f"FAILED in {report['failed_in']}: {type(e).__name__}: {e}")
    finally:
        prog.close()
        torch._C._set_graph_executor_optimize(optimize)
        torch.set_num_threads(threads)
    report["phases_s"] = prog.durations
    report["total_s"] = round(prog.elapsed(), 3)
    report["result"] = {0: "PASS", 1: "FAIL (package and reference differ)", 2: "ERROR"}[code]
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "gpu_check.json"
    report["json"] = str(path)
    path.write_text(json.dumps(report, indent=2, default=str) + "\n")
    print_table(report)
    return code


if __name__ == "__main__":
    sys.exit(main())
