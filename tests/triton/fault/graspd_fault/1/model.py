"""graspd_vcot's interface (models/vcot/triton_model.py) with faults instead of a model, for the
remote backend's tests. By OBJECT:
  "slow"      sleeps 3 s, then the valid answer
  "garbage"   ANSWER = b"this is not json"
  "oversized" ANSWER = 6 MiB of JSON-ish bytes (over a 4 MiB receive limit)
  "no_answer" an output named OTHER instead of ANSWER
  "error"     a TritonError("fault model: asked to fail") for that request
  otherwise   a valid lm answer (VALID_ANSWER): detect locs (100, 100, 300, 300), the bbox, crop and
              grasp decoded from them as vcot/reference.py decodes (box_from_locs, crop_region,
              decode_grasp_lm; copied below, checked against reference in models/tests/test_triton.py).
A PACKAGE_ID other than "fault0000000000" is refused as graspd_vcot refuses it; so is an IMAGE
that is not u8[n, 416, 416, 3].
"""

import json
import time

import numpy as np
import triton_python_backend_utils as pb_utils

PACKAGE_ID = "fault0000000000"
W = 416
LOC0 = 1024
DETECT_LOCS = [100, 100, 300, 300]  # y1 x1 y2 x2
GRASP_LOCS = [200, 200, 100, 50, 384]  # x y w h theta: inside the box, so the answer passes graspd's checks


def crop_region(box, width=W, height=W):
    """vcot/reference.py crop_region (VCoT's crop_bbox), integer arithmetic. A copy: this fake loads in a bare
    Triton Python (numpy only), where vcot and torch are not importable."""
    x1, y1, x2, y2 = box
    if x1 + y1 + x2 + y2 < 5:
        s = max(width, height)
        x1, y1, x2, y2 = x1 * s, y1 * s, x2 * s, y2 * s
    if width > height:
        o = (width - height) // 2
        y1, y2 = max(0, y1 - o), max(0, y2 - o)
    else:
        o = (height - width) // 2
        x1, x2 = max(0, x1 - o), max(0, x2 - o)
    cx, cy = (x1 + x2) // 2, (y1 + y2) // 2
    half = max(max((x2 - x1) // 2, (y2 - y1) // 2) + 15, 50)
    if cx - half < 0:
        cx += half - cx
    if cy - half < 0:
        cy += half - cy
    if cx + half > width:
        cx -= cx + half - width
    if cy + half > height:
        cy -= cy + half - height
    return [max(0, cx - half), max(0, cy - half), min(width, cx + half), min(height, cy + half)]


def valid_answer():
    y1, x1, y2, x2 = (int(n / 1023 * W) for n in DETECT_LOCS)
    bbox = [x1, y1, x2, y2]
    v = [n / 1023 for n in GRASP_LOCS]
    grasp = {"x": int(v[0] * W), "y": int(v[1] * W), "w": int(v[2] * W), "h": int(v[3] * W), "theta_deg": v[4] * 180}
    return {"package_id": PACKAGE_ID, "head": "lm", "detect_ids": [LOC0 + n for n in DETECT_LOCS], "bbox": bbox,
            "crop": crop_region(bbox), "actions": [], "grasp_ids": [LOC0 + n for n in GRASP_LOCS], "grasp": grasp,
            "error": None, "timings_ms": {"encode_image": 0.0, "detect": 0.0, "encode_crop": 0.0, "grasp": 0.0, "total": 0.0}}


VALID_ANSWER = valid_answer()
OVERSIZED = b'{"pad": "' + b"x" * (6 * 1024 * 1024) + b'"}'


def _str(x):
    return x.decode("utf-8", "replace") if isinstance(x, bytes) else str(x)


class TritonPythonModel:
    def initialize(self, args):
        self.name = args["model_name"]

    def _one(self, request):
        def get(name):
            t = pb_utils.get_input_tensor_by_name(request, name)
            if t is None:
                raise ValueError(f"input {name} missing")
            return t.as_numpy()

        image, obj, pid = get("IMAGE"), get("OBJECT").reshape(-1), get("PACKAGE_ID").reshape(-1)
        if image.dtype != np.uint8 or image.ndim != 4 or tuple(image.shape[1:]) != (W, W, 3):
            raise ValueError(f"IMAGE is {image.dtype}{list(image.shape)}; this model takes uint8 [n, {W}, {W}, 3]")
        n = image.shape[0]
        if obj.shape[0] != n or pid.shape[0] != n:
            raise ValueError(f"IMAGE has {n} rows, OBJECT {obj.shape[0]}, PACKAGE_ID {pid.shape[0]}")
        out = []
        for i in range(n):
            p, o = _str(pid[i]), _str(obj[i])
            if p != PACKAGE_ID:
                raise ValueError(f"package id {p} requested; this server serves {PACKAGE_ID} (fault)")
            if o == "error":
                raise ValueError("fault model: asked to fail")
            if o == "no_answer":
                return pb_utils.InferenceResponse(
                    output_tensors=[pb_utils.Tensor("OTHER", np.array([[b"no answer here"]] * n, dtype=np.object_))])
            if o == "slow":
                time.sleep(3.0)
            if o == "garbage":
                out.append(b"this is not json")
            elif o == "oversized":
                out.append(OVERSIZED)
            else:
                out.append(json.dumps(VALID_ANSWER).encode())
        return pb_utils.InferenceResponse(
            output_tensors=[pb_utils.Tensor("ANSWER", np.array(out, dtype=np.object_).reshape(n, 1))])

    def execute(self, requests):
        responses = []
        for r in requests:
            try:
                responses.append(self._one(r))
            except Exception as e:  # this request only
                msg = str(e) if str(e).startswith("fault model") else f"{self.name}: {e}"
                responses.append(pb_utils.InferenceResponse(error=pb_utils.TritonError(msg)))
        return responses
