"""graspd on a real Triton Inference Server (scripts/setup-triton.sh, scripts/triton-serve.sh):
a repository written by models/triton_repo.py for the shipped fp32 and int8 packages, plus the
fault fakes of tests/triton/fault, served on free loopback ports, queried over HTTP/JSON; and
graspd's C++ kernels built for Python (vcot/kernels.py), and the server's query path
(vcot/serve.py) against reference.run_query.

Needs: scripts/setup-triton.sh (the server, its venv), target/debug/graspd-model (set-up builds it), target/models/
sees-fast-{fp32,int8} (scripts/setup.sh). Missing pieces fail with the command that makes them.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import statistics
import subprocess
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parents[2]
FRAME = ROOT / "firmware_config/recorded-sim/frame_000.png"
PACKAGES = {"graspd_fp32": ROOT / "target/models/sees-fast-fp32", "graspd_int8": ROOT / "target/models/sees-fast-int8"}
FAULT_REPO = ROOT / "tests/triton/fault"
GRASPD = ROOT / "target/debug/graspd-model"  # what scripts/setup.sh builds (graspd runs it for infer)
PY = ROOT / ".venv/bin/python"


def need(path: Path, fix: str) -> None:
    if not path.exists():
        pytest.fail(f"{path} is missing: run {fix}", pytrace=False)


# --- graspd's kernels in Python ------------------------------------------------------------------
KERNEL_CHECK = r"""
import json, sys, torch
from pathlib import Path
from vcot.kernels import OPS, build_kernels, fast_kernel_calls, load_kernels
lib = load_kernels(build_kernels(Path(sys.argv[1])))
import vcot.common as common
assert not hasattr(common, "_GRASPD_LIB"), "common.py registered its ATen ops over the C++ ones"
torch.manual_seed(0)
x, w = torch.randn(7, 539), torch.randn(539)
got, want = torch.ops.graspd.rms_norm(x, w, 1e-6), common._rms_norm_aten(x, w, 1e-6)
q = torch.randn(1, 5, 2, 32).transpose(1, 2)  # [B, H, T, D] with unit stride on D, as the layers give it
c, s = torch.randn(1, 5, 32), torch.randn(1, 5, 32)
g = torch.linspace(-20, 20, 4001)
print(json.dumps({
    "ops": [op for op in OPS if lib.graspd_has_op(op.encode()) == 1],
    "rms_norm_max_abs": float((got - want).abs().max()),
    "rope_equal": bool(torch.equal(torch.ops.graspd.rope(q, c, s), common._rope_aten(q, c, s))),
    "gelu_max_abs": float((torch.ops.graspd.gelu_tanh(g) - torch.nn.functional.gelu(g, approximate="tanh")).abs().max()),
    "calls": {op: fast_kernel_calls(lib, op) for op in OPS},
}))
"""


def test_kernels_build_and_match_aten(tmp_path):
    """The .so registers graspd's 3 ops; C++ rms_norm equals ATen's within 1e-6, rope bit for bit; a
    second build reuses the library (stamp). In a subprocess: common.py's ATen registration may
    already own the graspd namespace in this one."""
    from vcot.kernels import LIB_NAME, STAMP_NAME, build_kernels

    out = tmp_path / "k"
    cache = ROOT / "target/kernels"
    if (cache / LIB_NAME).exists():  # a copy of the cached build: the stamp decides, no compile
        out.mkdir()
        for f in (LIB_NAME, STAMP_NAME):
            (out / f).write_bytes((cache / f).read_bytes())
    r = subprocess.run([str(PY), "-c", KERNEL_CHECK, str(out)], capture_output=True, text=True, cwd=ROOT / "models",
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["ops"] == ["graspd::gelu_tanh", "graspd::rms_norm", "graspd::rope"]
    assert got["rms_norm_max_abs"] <= 1e-6, got
    assert got["rope_equal"], got
    assert got["gelu_max_abs"] <= 1e-5, got
    assert all(n >= 1 for n in got["calls"].values()), got  # the C++ CPU kernels ran, not ATen's
    stamp = json.loads((out / STAMP_NAME).read_text())
    import torch

    assert stamp["torch"] == torch.__version__
    mtime = (out / LIB_NAME).stat().st_mtime_ns
    assert build_kernels(out) == out / LIB_NAME and (out / LIB_NAME).stat().st_mtime_ns == mtime


def test_fast_query_equals_run_query():
    """vcot/serve.py's FastQuery (the server's path) gives reference.run_query's answer."""
    from vcot.reference import siglip_pixels, working_image
    from vcot.runner import TorchScriptRunner
    from vcot.serve import FastQuery, check_against_reference, siglip_table

    for pkg in PACKAGES.values():
        need(pkg / "manifest.json", "scripts/setup.sh")
    img = Image.open(FRAME)
    img.load()
    W = working_image(img)
    for pkg in PACKAGES.values():
        runner = TorchScriptRunner(pkg, keep_logits=False)
        fast, ref = check_against_reference(runner, img, "cup")
        assert fast == ref
        # the pixels, bit for bit, of the working image and of a crop
        fq = FastQuery(runner)
        for im in (W, W.crop((45, 37, 267, 259))):
            assert np.array_equal(fq.pixels(im).numpy(), siglip_pixels(im)[None].numpy())
    assert siglip_table().dtype == np.float32


# --- the server ----------------------------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def http(port: int, method: str, path: str, body: bytes | None = None, headers: dict | None = None,
         timeout: float = 60) -> tuple[int, bytes]:
    req = urllib.request.Request(f"http://127.0.0.1:{port}{path}", data=body, method=method, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def working_u8() -> np.ndarray:
    from vcot.reference import working_image

    return np.asarray(working_image(Image.open(FRAME)), dtype=np.uint8)


def infer_json(port: int, model: str, image: np.ndarray, obj: str, pid: str) -> tuple[int, dict]:
    """POST /v2/models/MODEL/infer, all JSON (IMAGE as UINT8 data). (status, ANSWER dict | error body)."""
    body = {"inputs": [
        {"name": "IMAGE", "shape": [1, *image.shape], "datatype": "UINT8", "data": image.reshape(-1).tolist()},
        {"name": "OBJECT", "shape": [1, 1], "datatype": "BYTES", "data": [obj]},
        {"name": "PACKAGE_ID", "shape": [1, 1], "datatype": "BYTES", "data": [pid]}]}
    return _parse(*http(port, "POST", f"/v2/models/{model}/infer", json.dumps(body).encode(),
                        {"Content-Type": "application/json"}))


def infer_binary(port: int, model: str, image: np.ndarray, obj: str, pid: str) -> tuple[int, dict]:
    """The same with IMAGE as binary data (Triton's binary tensor extension); ANSWER in the JSON."""
    raw = np.ascontiguousarray(image).tobytes()
    head = json.dumps({"inputs": [
        {"name": "IMAGE", "shape": [1, *image.shape], "datatype": "UINT8", "parameters": {"binary_data_size": len(raw)}},
        {"name": "OBJECT", "shape": [1, 1], "datatype": "BYTES", "data": [obj]},
        {"name": "PACKAGE_ID", "shape": [1, 1], "datatype": "BYTES", "data": [pid]}],
        "outputs": [{"name": "ANSWER", "parameters": {"binary_data": False}}]}).encode()
    return _parse(*http(port, "POST", f"/v2/models/{model}/infer", head + raw,
                        {"Content-Type": "application/octet-stream", "Inference-Header-Content-Length": str(len(head))}))


def _parse(status: int, data: bytes) -> tuple[int, dict]:
    body = json.loads(data)
    if status != 200:
        return status, body
    out = {o["name"]: o for o in body["outputs"]}
    if "ANSWER" not in out:
        return status, {"outputs": body["outputs"]}
    raw = out["ANSWER"]["data"][0]
    try:
        return status, json.loads(raw)
    except ValueError:
        return status, {"raw": raw}


@pytest.fixture(scope="module")
def triton(tmp_path_factory):
    """One server for the module: the two packages' models + the fault fakes. Yields (http port, ids)."""
    need(ROOT / "target/triton/server/bin/tritonserver", "scripts/setup-triton.sh")
    need(ROOT / "target/triton/venv/bin/python", "scripts/setup-triton.sh")
    from vcot.triton_repo import write_repo

    repo = tmp_path_factory.mktemp("triton_repo")
    ids = {}
    for name, pkg in PACKAGES.items():
        need(pkg / "manifest.json", "scripts/setup.sh")
        ids[name] = write_repo(pkg, repo, name=name, threads=1)["package_id"]
    hport, gport = free_port(), free_port()
    log = repo.parent / "tritonserver.log"
    proc = subprocess.Popen([str(ROOT / "scripts/triton-serve.sh"), "--repo", str(repo), "--repo", str(FAULT_REPO),
                             "--http-port", str(hport), "--grpc-port", str(gport)],
                            stdout=open(log, "wb"), stderr=subprocess.STDOUT, start_new_session=True)
    try:
        t0 = time.monotonic()
        while True:
            if proc.poll() is not None:
                pytest.fail(f"tritonserver exited ({proc.returncode}); log {log}:\n{log.read_text()[-3000:]}", pytrace=False)
            try:
                if http(hport, "GET", "/v2/health/ready", timeout=2)[0] == 200:
                    break
            except OSError:
                pass
            if time.monotonic() - t0 > 90:
                pytest.fail(f"tritonserver not ready after 90 s; log {log}:\n{log.read_text()[-3000:]}", pytrace=False)
            time.sleep(0.25)
        print(f"\ntritonserver ready in {time.monotonic() - t0:.1f} s (http {hport}, grpc {gport})")
        yield hport, ids
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)  # the session started above: the server and its stubs
            proc.wait()


def graspd_infer(pkg: Path) -> dict:
    need(GRASPD, "cargo build")
    r = subprocess.run([str(GRASPD), "infer", "--model", str(pkg), "--image", str(FRAME), "--object", "cup", "--json"],
                       capture_output=True, text=True, timeout=120, env={**os.environ, "OMP_NUM_THREADS": "2"})
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout)


@pytest.mark.parametrize("name", list(PACKAGES))
def test_answer_equals_graspd_infer(triton, name):
    port, ids = triton
    want = graspd_infer(PACKAGES[name])
    status, ans = infer_json(port, name, working_u8(), "cup", ids[name])
    assert status == 200, ans
    assert ans["package_id"] == ids[name] and ans["head"] == want["head"] == "lm" and ans["error"] is None
    assert ans["detect_ids"] == want["detect_token_ids"]
    assert ans["bbox"] == want["bbox_px"]
    assert ans["crop"] == want["crop_px"]
    assert ans["grasp_ids"] == want["grasp_token_ids"] and ans["actions"] == []
    assert ans["grasp"] == want["grasp"]
    assert set(ans["timings_ms"]) == {"encode_image", "detect", "encode_crop", "grasp", "total"}
    if name == "graspd_fp32":
        assert ans["bbox"] == [60, 58, 253, 238]
        assert (ans["grasp"]["x"], ans["grasp"]["y"], ans["grasp"]["w"], ans["grasp"]["h"]) == (176, 161, 140, 46)
    # the binary form gives the same answer; its round trip, for the report
    W = working_u8()
    ts = []
    for _ in range(8):
        t0 = time.perf_counter()
        status, b = infer_binary(port, name, W, "cup", ids[name])
        ts.append((time.perf_counter() - t0) * 1e3)
        assert status == 200
    b.pop("timings_ms"), ans.pop("timings_ms")
    assert b == ans
    print(f"\n{name}: HTTP round trip p50 {statistics.median(ts):.1f} ms (binary IMAGE, {len(ts)} queries)")


def test_wrong_package_id_fails_alone(triton):
    """A request with another package's id is refused naming both ids; a good one sent at the same
    moment (possibly in the same batch) still answers."""
    port, ids = triton
    W = working_u8()
    out = {}

    def go(key, pid):
        out[key] = infer_binary(port, "graspd_fp32", W, "cup", pid)

    threads = [threading.Thread(target=go, args=("bad", ids["graspd_int8"])),
               threading.Thread(target=go, args=("good", ids["graspd_fp32"]))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    status, body = out["bad"]
    assert status != 200
    assert ids["graspd_int8"] in body["error"] and ids["graspd_fp32"] in body["error"], body
    assert "sees-fast-fp32" in body["error"]
    status, ans = out["good"]
    assert status == 200 and ans["bbox"] == [60, 58, 253, 238], ans
    # a wrong image shape is refused too
    status, body = infer_binary(port, "graspd_fp32", W[:208], "cup", ids["graspd_fp32"])
    assert status != 200 and "IMAGE" in body["error"], body


def test_fault_models(triton):
    from vcot.reference import box_from_locs, crop_region, decode_grasp_lm

    port, _ = triton
    W = working_u8()
    assert http(port, "GET", "/v2/models/graspd_broken/ready")[0] != 200
    assert http(port, "GET", "/v2/models/graspd_fault/ready")[0] == 200
    status, ans = infer_binary(port, "graspd_fault", W, "cup", "fault0000000000")
    assert status == 200
    locs = [i - 1024 for i in ans["detect_ids"]]
    box, err = box_from_locs(locs)
    assert err is None and ans["bbox"] == list(box) and ans["crop"] == list(crop_region(box))
    assert ans["grasp"] == decode_grasp_lm([i - 1024 for i in ans["grasp_ids"]])
    status, body = infer_binary(port, "graspd_fault", W, "error", "fault0000000000")
    assert status != 200 and body["error"] == "fault model: asked to fail", body
    status, ans = infer_binary(port, "graspd_fault", W, "garbage", "fault0000000000")
    assert status == 200 and ans == {"raw": "this is not json"}
    status, ans = infer_binary(port, "graspd_fault", W, "no_answer", "fault0000000000")
    assert status == 200 and ans == {"outputs": []}, ans  # OTHER is not in the config: Triton drops it
    status, ans = infer_binary(port, "graspd_fault", W, "oversized", "fault0000000000")
    assert status == 200 and len(ans["pad"]) == 6 * 1024 * 1024
