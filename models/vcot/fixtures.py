#!/usr/bin/env python3
"""Build the test fixtures for graspd's Rust parity tests in ONE Python process (imports cost ~8 s).

Layout written under OUT (default <repo>/target/fixtures, git-ignored):

  scenes/<name>.png                     test frames (640x480 camera-like, 416x416, 360x480 portrait)
  checkpoints/tiny-{mlp,lm}/            random checkpoints (released layout), seeds chosen so the
                                        demo frame decodes a valid box + in-image grasp
  packages/tiny-{mlp,lm}-{fp32,int8}/   model packages (export.py), each with
  (and tiny-{mlp-seed11,lm-seed111}-fp32, two more seeds for parity)
      expected/<case>.json              the HF reference's result (ids, box, crop, actions, grasp)
      expected/<case>.safetensors       its intermediate tensors (pixel values, features, logits, ids)
      expected/parity.json              reference vs this package through TorchScript, per case
  jpeg/                                 JPEGs + Pillow's decode of each (make_jpeg_cases.py)
  dataset/                            synthetic Grasp-Anything-layout set (make_dataset.py, 8 scenes)
                                        + dataset/labels.jsonl (convert_dataset.py) for `graspd eval`
  int8_vs_fp32.json                     how far each int8 package is from its fp32 twin
  cases.json                            the (case, image, object) list
  STAMP                                 hash of the generator sources: a rerun with the same hash
                                        and all outputs present does nothing (idempotent, fast)

The expected files come from reference.py's HFRunner (transformers' own forward). For int8
packages the reference runs on the same torch.ao dynamically quantized modules, so "expected"
is what a correct runtime must produce from that package.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
import time
from pathlib import Path

MODELS = Path(__file__).resolve().parents[1]  # models/: this package, its entry points, make_fixtures.sh
REPO = MODELS.parent
DEMO_OBJECT = "cup"
# (case name, scene, object). Several objects per scene so turn-1 prompts differ in length.
CASES = [
    ("demo_cup", "frame_000", DEMO_OBJECT),
    ("demo_blue_box", "frame_000", "blue box"),
    ("square_ball", "tabletop_416", "green ball"),
    ("portrait_cutting_board", "portrait_360x480", "cutting board"),
]


def sources_hash() -> str:
    """Generator sources + library versions: cheap to compute before importing torch."""
    from importlib.metadata import version

    h = hashlib.sha256()
    for f in sorted(MODELS.glob("*.py")) + sorted(MODELS.glob("vcot/*.py")) + [MODELS / "make_fixtures.sh"]:
        if f.exists():
            h.update(f.relative_to(MODELS).as_posix().encode() + f.read_bytes())
    for pkg in ("torch", "transformers", "tokenizers", "pillow"):
        h.update(f"{pkg}=={version(pkg)}".encode())
    return h.hexdigest()


def _heavy_imports() -> None:
    """torch + transformers take ~8 s to import; only pay that when something must be rebuilt."""
    global torch, TorchScriptRunner, compare, export, prepare_model, write_checkpoint, generate_dataset
    global DEMO_FRAME, tabletop_scene, HFRunner, dump, run_query, WORKING_SIZE, load_checkpoint, log, convert
    global load_file, save_file
    import torch  # noqa: F401
    from safetensors.torch import load_file, save_file
    from .checkpoint import write_checkpoint
    from .common import WORKING_SIZE, load_checkpoint, log
    from .convert_dataset import convert
    from .dataset import generate as generate_dataset
    from .export import compare, export, prepare_model
    from .reference import HFRunner, dump, run_query
    from .runner import TorchScriptRunner
    from .scene import DEMO_FRAME, tabletop_scene


def make_scenes(out: Path) -> dict[str, Path]:
    out.mkdir(parents=True, exist_ok=True)
    if not DEMO_FRAME.exists():
        DEMO_FRAME.parent.mkdir(parents=True, exist_ok=True)
        tabletop_scene(seed=0).save(DEMO_FRAME, optimize=True)
    scenes = {"frame_000": out / "frame_000.png", "tabletop_416": out / "tabletop_416.png",
              "portrait_360x480": out / "portrait_360x480.png"}
    shutil.copyfile(DEMO_FRAME, scenes["frame_000"])
    tabletop_scene(seed=1, size=(416, 416), cup_at=(0.6, 0.4)).save(scenes["tabletop_416"])
    tabletop_scene(seed=2, size=(360, 480), cup_at=(0.5, 0.3)).save(scenes["portrait_360x480"])
    return scenes


def valid(res) -> bool:
    g = res.grasp
    return bool(res.ok and 0 <= g["x"] < WORKING_SIZE and 0 <= g["y"] < WORKING_SIZE and g["w"] > 0 and g["h"] > 0)


def search_checkpoint(out: Path, head: str, scenes: dict[str, Path], start: int, tries: int = 200) -> int:
    """Seeds from `start` up until the demo case is valid and at least one other case fails or
    succeeds differently (we want both outcomes covered is not guaranteed; we take the first seed
    where the demo is valid and at least 2 of the cases decode)."""
    for seed in range(start, start + tries):
        write_checkpoint(out, "tiny", head, seed, demo=True, layout="graspd")
        runner = HFRunner(load_checkpoint(out), "prefix_bidirectional")
        results = [run_query(runner, scenes[s], o) for _, s, o in CASES]
        n_ok = sum(valid(r) for r in results)
        log(f"  {head} seed {seed}: demo {'valid' if valid(results[0]) else 'invalid'}, {n_ok}/{len(CASES)} cases valid")
        if valid(results[0]) and n_ok >= 2:
            return seed
    raise SystemExit(f"no seed in [{start}, {start + tries}) gives a valid demo query for head {head}")


def expected_for_package(ckpt: Path, pkg: Path, head: str, quantize: str | None, scenes: dict[str, Path],
                         mask: str = "prefix_bidirectional") -> dict:
    ref_runner = HFRunner(prepare_model(ckpt, "fp32", head, None, quantize), mask)
    ts_runner = TorchScriptRunner(pkg)
    exp = pkg / "expected"
    exp.mkdir(exist_ok=True)
    parity = {}
    results = {}
    for case, scene, obj in CASES:
        t = time.perf_counter()
        ref = run_query(ref_runner, scenes[scene], obj)
        ref_ms = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        got = run_query(ts_runner, scenes[scene], obj)
        ts_ms = (time.perf_counter() - t) * 1e3
        ref.timings_ms = {}  # expected files must not change between runs
        dump(ref, exp, case)
        rep = compare(ref, got)
        rep.update(reference_ms=round(ref_ms, 1), torchscript_ms=round(ts_ms, 1), ok=ref.ok, error=ref.error)
        parity[case] = rep
        results[case] = ref
        exact = all(v for k, v in rep.items() if k.endswith("_equal"))
        log(f"  {pkg.name}/{case}: ok={ref.ok} exact={exact} "
            + " ".join(f"{k[13:]}={v:.1e}" for k, v in rep.items() if k.startswith("max_abs_diff_")))
        if not exact:
            raise SystemExit(f"PARITY FAILURE {pkg.name}/{case}: {rep}")
    (exp / "parity.json").write_text(json.dumps(parity, indent=1) + "\n")
    return results


def int8_report(fp: dict, q: dict) -> dict:
    rep = {}
    for case in fp:
        a, b = fp[case], q[case]
        r = {"turn1_ids_equal": a.detect_token_ids == b.detect_token_ids, "box_equal": a.bbox_px == b.bbox_px,
             "grasp_equal": a.grasp == b.grasp, "fp32_grasp": a.grasp, "int8_grasp": b.grasp}
        if a.actions and b.actions:
            r["max_abs_diff_actions"] = max(abs(x - y) for x, y in zip(a.actions, b.actions))
        if a.grasp_token_ids is not None:
            r["turn2_ids_equal"] = a.grasp_token_ids == b.grasp_token_ids
        rep[case] = r
    return rep


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", type=Path, nargs="?", default=REPO / "target" / "fixtures")
    ap.add_argument("--force", action="store_true", help="rebuild even if STAMP matches")
    args = ap.parse_args()
    out: Path = args.out
    stamp = out / "STAMP"
    h = sources_hash()
    demo_frame = REPO / "firmware_config" / "recorded" / "frame_000.png"
    if not args.force and stamp.exists() and stamp.read_text().strip() == h and demo_frame.exists():
        print(f"fixtures in {out} are up to date (STAMP {h[:12]})", file=sys.stderr)
        return
    _heavy_imports()
    torch.set_num_threads(1)
    t_all = time.perf_counter()
    timings: dict[str, float] = {}
    t = time.perf_counter()
    scenes = make_scenes(out / "scenes")
    timings["scenes"] = time.perf_counter() - t
    from .jpeg_cases import write_cases as write_jpeg_cases

    write_jpeg_cases(out / "jpeg")
    t = time.perf_counter()
    ds = out / "dataset"
    if ds.exists():
        shutil.rmtree(ds)
    generate_dataset(ds, scenes=8, seed=0)
    convert(ds, ds / "labels.jsonl", None)
    timings["dataset"] = time.perf_counter() - t
    (out / "cases.json").write_text(json.dumps(
        [{"case": c, "image": f"scenes/{s}.png", "object": o} for c, s, o in CASES], indent=1) + "\n")

    results: dict[str, dict] = {}

    def package(name: str, ckpt: Path, head: str, quant: str | None, mask: str = "prefix_bidirectional") -> None:
        """Export `ckpt` as packages/<name> and record the reference's expected results."""
        t = time.perf_counter()
        pkg = out / "packages" / name
        if pkg.exists():
            shutil.rmtree(pkg)
        export(ckpt, pkg, "fp32", quant, "cpu", head, mask=mask)
        results[name] = expected_for_package(ckpt, pkg, head, quant, scenes, mask)
        timings[f"package_{name}"] = time.perf_counter() - t

    for head, start in (("mlp", 0), ("lm", 100)):
        t = time.perf_counter()
        ckpt = out / "checkpoints" / f"tiny-{head}"
        log(f"[checkpoint] tiny-{head}: searching seeds for a valid demo query")
        seed = search_checkpoint(ckpt, head, scenes, start)
        log(f"[checkpoint] tiny-{head}: seed {seed}")
        timings[f"checkpoint_{head}"] = time.perf_counter() - t
        for quant in (None, "int8"):
            package(f"tiny-{head}-{'int8' if quant else 'fp32'}", ckpt, head, quant)
    # More seeds for the Rust parity test, taken as they come (no search): whatever they
    # decode, successes and refusals alike, the runtime must reproduce.
    for head, seed in (("mlp", 11), ("lm", 111)):
        t = time.perf_counter()
        ckpt = out / "checkpoints" / f"tiny-{head}-seed{seed}"
        write_checkpoint(ckpt, "tiny", head, seed, demo=True, layout="graspd")
        timings[f"checkpoint_{head}_seed{seed}"] = time.perf_counter() - t
        package(f"tiny-{head}-seed{seed}-fp32", ckpt, head, None)
    # The causal mask convention (how FA2 training ran): the runtime's prompts then carry a
    # bias, where prefix-bidirectional packages run the unbiased *_visible methods.
    for head in ("mlp", "lm"):
        package(f"tiny-{head}-causal-fp32", out / "checkpoints" / f"tiny-{head}", head, None, "causal")
    # A broken model: NaN in the final norm. The runtime must refuse its output with a typed
    # error (the package's next_token flags non-finite hidden states), never decode a grasp.
    t = time.perf_counter()
    bad = out / "checkpoints" / "tiny-mlp-nan"
    if bad.exists():
        shutil.rmtree(bad)
    shutil.copytree(out / "checkpoints" / "tiny-mlp", bad)
    w = load_file(str(bad / "model.safetensors"))
    w["language_model.model.norm.weight"] = torch.full_like(w["language_model.model.norm.weight"], float("nan"))
    save_file(w, str(bad / "model.safetensors"))
    nan_pkg = out / "packages-broken" / "tiny-mlp-nan-fp32"
    if nan_pkg.exists():
        shutil.rmtree(nan_pkg)
    export(bad, nan_pkg, "fp32", None, "cpu", "mlp")
    timings["package_tiny-mlp-nan-fp32"] = time.perf_counter() - t
    cmp = {h: int8_report(results[f"tiny-{h}-fp32"], results[f"tiny-{h}-int8"]) for h in ("mlp", "lm")}
    (out / "int8_vs_fp32.json").write_text(json.dumps(cmp, indent=1) + "\n")
    timings["total"] = time.perf_counter() - t_all
    log("timings (s): " + ", ".join(f"{k}={v:.1f}" for k, v in timings.items()))
    stamp.write_text(h + "\n")


if __name__ == "__main__":
    main()
