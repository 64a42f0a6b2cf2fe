"""vcot/gpu_check.py on the CPU with the tiny preset: the script a GPU machine runs once
(scripts/gpu-check.sh) works end to end before any GPU sees it.

Run: .venv/bin/python -m pytest models/tests/test_gpu_check.py -q
"""

from __future__ import annotations

import json
import math

import pytest
import torch
from safetensors import safe_open

from vcot import export as export_mod
from vcot import gpu_check
from vcot.checkpoint import PRESETS
from vcot.export import compare, export
from vcot.reference import ReferenceOptions, load_reference, run_query
from vcot.runner import TorchScriptRunner
from vcot.scene import tabletop_scene

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("gpu-check")
    code = gpu_check.main(["--device", "cpu", "--preset", "tiny", "--dtype", "fp32", "--queries", "2",
                           "--warmup", "1", "--threads", "1", "--out", str(out), "--keep"])
    return code, out, json.loads((out / "gpu_check.json").read_text())


def test_cpu_tiny_check_passes_and_reports(run):
    code, out, r = run
    assert code == 0 and r["result"] == "PASS", r.get("error")
    assert r["equal"] and r["query_ok"]
    eq = {k: v for k, v in r["compare"].items() if k.endswith("_equal")}
    assert {"turn1_ids_equal", "box_equal", "grasp_equal"} <= set(eq) and all(eq.values()), r["compare"]
    assert r["reference_result"]["bbox_px"] == r["package_result"]["bbox_px"] is not None
    assert r["reference_result"]["grasp"] == r["package_result"]["grasp"] is not None
    for name in ("package", "reference"):
        lat = r["latency"][name]
        assert lat["n"] == 2 and lat["warmup"] == 1 and lat["same_result_every_query"]
        assert 0 < lat["min_ms"] <= lat["median_ms"] <= lat["p90_ms"] <= lat["max_ms"]
    assert r["package_over_reference"] > 0
    assert all(r["phases_s"][k] > 0 for k in ("checkpoint", "export", "load package", "load reference"))
    assert r["package_bytes"] > 0 and {"decoder.pt", "manifest.json"} <= set(r["package_files"])
    assert r["environment"]["torch"] == torch.__version__ and r["dtype"] == "fp32"
    assert (out / "scene.png").exists()
    # The pre-flight size estimate (what full3b's RAM/disk/GPU check rests on) counts every weight.
    with safe_open(str(out / "checkpoint" / "model.safetensors"), framework="pt") as st:
        assert r["params"] == sum(math.prod(st.get_slice(k).get_shape()) for k in st.keys())
    assert torch._C._get_graph_executor_optimize()  # restored after the check


def test_full3b_is_the_released_depth():
    p, q = PRESETS["full3b"], PRESETS["layer3b"]
    assert (p.vision_layers, p.text_layers) == (27, 26)
    assert {k: v for k, v in vars(p).items() if not k.endswith("_layers")} == \
        {k: v for k, v in vars(q).items() if not k.endswith("_layers")}
    assert 3.0e9 < gpu_check.preset_params(p, "mlp", untied=False) < 3.1e9  # PaliGemma2-3B: 3.03 B


def test_device_wrappers_on_cpu(run):
    """The pieces that carry the reference and the package to the GPU, run on the CPU: the same
    results as the plain runners, and torch's factories restored afterwards."""
    _, out, r = run
    ck, tok, pkg = out / "checkpoint", out / "checkpoint-tokenizer", out / "package"
    image = tabletop_scene(seed=r["scene_seed"])
    plain = run_query(load_reference(ck, ReferenceOptions(tokenizer=tok)), image, "cup")
    before = torch.arange
    for mode in ("factories", "context"):
        hf = gpu_check.DeviceHFRunner(load_reference(ck, ReferenceOptions(tokenizer=tok)), torch.device("cpu"), mode)
        rep = compare(plain, run_query(hf, image, "cup"))
        assert gpu_check._equal(rep) and rep["max_abs_diff_turn1_step_logits"] == 0.0, (mode, rep)
    assert torch.arange is before
    with gpu_check.factories_on(torch.device("meta")):
        assert torch.zeros(2).is_meta and torch.tensor([1]).is_meta and not torch.zeros(2, device="cpu").is_meta
    assert not torch.zeros(2).is_meta
    ts = TorchScriptRunner(pkg, device="cpu")
    assert ts.device == torch.device("cpu")
    assert gpu_check._equal(compare(plain, run_query(ts, image, "cup")))


def test_non_cpu_freeze_keeps_parity(run, tmp_path, monkeypatch):
    """A CUDA export freezes without torch's frozen-graph passes (export._freeze): that path,
    taken here on CPU weights, still gives a package that matches the reference."""
    _, out, r = run
    ck, tok = out / "checkpoint", out / "checkpoint-tokenizer"
    freeze = export_mod._freeze
    monkeypatch.setattr(export_mod, "_freeze", lambda traced, methods, device: freeze(traced, methods, "cuda"))
    pkg = tmp_path / "pkg"
    export(ck, pkg, tokenizer=tok)
    assert hasattr(torch.jit.load(str(pkg / "decoder.pt")), "grasp_visible")
    image = tabletop_scene(seed=r["scene_seed"])
    rep = compare(run_query(load_reference(ck, ReferenceOptions(tokenizer=tok)), image, "cup"),
                  run_query(TorchScriptRunner(pkg), image, "cup"))
    assert gpu_check._equal(rep), rep


@pytest.mark.skipif(torch.cuda.is_available(), reason="the error path needs a machine without CUDA")
def test_no_cuda_is_an_error_with_a_report(tmp_path):
    code = gpu_check.main(["--device", "cuda", "--preset", "tiny", "--out", str(tmp_path)])
    r = json.loads((tmp_path / "gpu_check.json").read_text())
    assert code == 2 and r["result"] == "ERROR" and "CUDA" in r["error"] and r["failed_in"] == "set-up"
