"""Triton Python-backend model serving one graspd model package (copied as <repo>/<name>/1/model.py
by models/triton_repo.py; not imported by the tooling itself).

Beside this file: package/ (the package), vcot/ (the tooling modules it imports), kernels/
(src/model/kernels.cpp, the library built from it for the repository's torch, its stamp).
Inputs (each request; with the batch dimension): IMAGE u8[n, W, W, 3] (the working image the
client built), OBJECT bytes[n, 1], PACKAGE_ID bytes[n, 1]. Output ANSWER bytes[n, 1]: one UTF-8
JSON answer per row (vcot/serve.py's FastQuery.run). A failed query is an answer; a protocol
problem (wrong package id, wrong shape, missing input) is that request's TritonError only.
"""

import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import triton_python_backend_utils as pb_utils

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))


def _param(cfg: dict, key: str, default: str | None = None) -> str:
    p = cfg.get("parameters", {}).get(key)
    if p is None:
        if default is None:
            raise RuntimeError(f"config.pbtxt has no parameter {key!r}")
        return default
    return p["string_value"]


def _load_kernels() -> None:
    """The repository's prebuilt graspd kernels; rebuilt for another torch when g++ is there."""
    from vcot import kernels

    kdir = HERE / "kernels"
    src = kdir / "kernels.cpp"
    if kernels.stamp_matches(kdir, src):
        kernels.load_kernels(kdir / kernels.LIB_NAME)
        return
    import torch

    if shutil.which(os.environ.get("CXX", "g++")) is None:
        have = "none"
        try:
            have = json.loads((kdir / kernels.STAMP_NAME).read_text()).get("torch", "none")
        except (OSError, ValueError):
            pass
        raise RuntimeError(f"graspd kernels in {kdir} were built for torch {have}, this server runs torch "
                           f"{torch.__version__} and has no g++ to rebuild them: rerun models/triton_repo.py "
                           "under this torch, or install g++ in the server's image")
    out = kdir if os.access(kdir, os.W_OK) else Path(tempfile.gettempdir()) / "graspd-kernels"
    kernels.load_kernels(kernels.build_kernels(out, src))


class TritonPythonModel:
    def initialize(self, args):
        import torch

        cfg = json.loads(args["model_config"])
        self.name = args["model_name"]
        self.package_id = _param(cfg, "graspd_package_id")
        self.package_name = _param(cfg, "graspd_package_name", "package")
        self.head = _param(cfg, "graspd_head")
        self.width = int(_param(cfg, "graspd_working_size"))
        threads = int(_param(cfg, "graspd_threads", "0"))
        if threads > 0:
            torch.set_num_threads(threads)
        torch._C._set_graph_executor_optimize(False)  # as the Rust runtime (src/model/torch/load.rs)
        _load_kernels()  # before vcot.common: its ATen fallbacks then stay unregistered
        from vcot.runner import TorchScriptRunner
        from vcot.serve import FastQuery

        device = "cpu"
        if args.get("model_instance_kind") == "GPU":
            device = f"cuda:{args.get('model_instance_device_id', '0')}"
        self.runner = TorchScriptRunner(HERE / "package", keep_logits=False, device=device)
        mf = self.runner.manifest
        if mf["head"] != self.head or int(mf["working_size"]) != self.width:
            raise RuntimeError(f"config.pbtxt (head {self.head}, working size {self.width}) does not match the "
                               f"package (head {mf['head']}, working size {mf['working_size']}): rerun models/triton_repo.py")
        self.query = FastQuery(self.runner)
        t0 = time.perf_counter()
        self.query.run(np.full((self.width, self.width, 3), 128, np.uint8), "object", self.package_id)
        import vcot

        pb_utils.Logger.log_info(f"{self.name}: package {self.package_name} ({self.package_id}) on {device}, "
                                 f"{threads or torch.get_num_threads()} threads, vcot from {Path(vcot.__file__).parent}, "
                                 f"warm-up {1e3 * (time.perf_counter() - t0):.0f} ms")

    def _one(self, request):
        def get(name):
            t = pb_utils.get_input_tensor_by_name(request, name)
            if t is None:
                raise ValueError(f"input {name} missing")
            return t.as_numpy()

        image, obj, pid = get("IMAGE"), get("OBJECT"), get("PACKAGE_ID")
        W = self.width
        if image.dtype != np.uint8 or image.ndim != 4 or tuple(image.shape[1:]) != (W, W, 3):
            raise ValueError(f"IMAGE is {image.dtype}{list(image.shape)}; this model takes uint8 [n, {W}, {W}, 3] "
                             "(the working image, with the batch dimension)")
        n = image.shape[0]
        obj, pid = obj.reshape(-1), pid.reshape(-1)
        if obj.shape[0] != n or pid.shape[0] != n:
            raise ValueError(f"IMAGE has {n} rows, OBJECT {obj.shape[0]}, PACKAGE_ID {pid.shape[0]}")
        answers = []
        for i in range(n):
            p = pid[i].decode("utf-8", "replace") if isinstance(pid[i], bytes) else str(pid[i])
            if p != self.package_id:
                raise ValueError(f"package id {p} requested; this server serves {self.package_id} ({self.package_name})")
            o = obj[i].decode("utf-8") if isinstance(obj[i], bytes) else str(obj[i])
            if not o.strip():
                raise ValueError("OBJECT is empty")
            ans = self.query.run(image[i], o, self.package_id)
            answers.append(json.dumps(ans).encode("utf-8"))
        out = np.array(answers, dtype=np.object_).reshape(n, 1)
        return pb_utils.InferenceResponse(output_tensors=[pb_utils.Tensor("ANSWER", out)])

    def execute(self, requests):
        responses = []
        for request in requests:
            try:
                responses.append(self._one(request))
            except Exception as e:  # this request only; the others of the batch still answer
                responses.append(pb_utils.InferenceResponse(error=pb_utils.TritonError(f"{self.name}: {e}")))
        return responses

    def finalize(self):
        self.runner = self.query = None
