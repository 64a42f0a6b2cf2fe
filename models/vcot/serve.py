"""The query a server runs (the Triton model of triton_repo.py): reference.run_query's algorithm
from an already-made working image, with the per-query Python costs cut, same results.

`FastQuery(runner).run(w_u8, obj)` takes the W x W x 3 uint8 working image the client built
(reference.working_image's output: no crop or resize here) and returns the answer dict of the
remote protocol (models/vcot/triton_repo.py's docstring). What differs from run_query, none of it
in the numbers:
- SigLIP's normalisation, x/255 in float64, then float32, (x - 0.5) / 0.5, is a function of the
  byte alone: a 256-entry table of exactly those float32 values, gathered (bit for bit the same);
- the prompts' ids (tokenized twice and compared in turn1_ids/turn2_ids) are cached per object;
- no intermediate tensors are kept, and the runner's greedy makes the attention bias only when a
  call takes it.
`check_against_reference` runs both and compares (tests/test_triton.py uses it).
"""

from __future__ import annotations

import time
from collections import OrderedDict

import numpy as np
import torch
from PIL import Image

from . import reference
from .common import IMAGE_MEAN, IMAGE_SIZE, IMAGE_STD, LM_HEAD_NEW_TOKENS, TURN1_NEW_TOKENS

PROMPT_CACHE = 256  # objects whose prompt ids are kept


def siglip_table() -> np.ndarray:
    """f32[256, 3]: siglip_pixels' value of byte v in channel c, computed as siglip_pixels does."""
    v = np.arange(256, dtype=np.uint8)[:, None].repeat(3, axis=1)
    x = (v.astype(np.float64) * (1 / 255)).astype(np.float32)
    return (x - np.asarray(IMAGE_MEAN, np.float32)) / np.asarray(IMAGE_STD, np.float32)


class FastQuery:
    def __init__(self, runner) -> None:
        self.runner = runner
        self.table = siglip_table()
        self._rows = [np.ascontiguousarray(self.table[:, c]) for c in range(3)]  # per channel
        self._prompts: OrderedDict[tuple[str, int], tuple[list[int], list[int]]] = OrderedDict()

    def pixels(self, img: Image.Image) -> torch.Tensor:
        """reference.siglip_pixels(img)[None], through the table."""
        u8 = np.asarray(img.resize((IMAGE_SIZE, IMAGE_SIZE), Image.Resampling.BICUBIC), dtype=np.uint8)
        x = np.empty((1, 3, IMAGE_SIZE, IMAGE_SIZE), np.float32)  # NCHW, filled channel by channel
        for c in range(3):
            np.take(self._rows[c], u8[:, :, c], out=x[0, c])
        return torch.from_numpy(x)

    def prompts(self, obj: str, n_img: int) -> tuple[list[int], list[int]]:
        key = (obj, n_img)
        got = self._prompts.get(key)
        if got is None:
            r = self.runner
            got = (reference.turn1_ids(r.tokenizer, r.ids, obj, n_img),
                   reference.turn2_ids(r.tokenizer, r.ids, obj, r.head, n_img))
            self._prompts[key] = got
            if len(self._prompts) > PROMPT_CACHE:
                self._prompts.popitem(last=False)
        else:
            self._prompts.move_to_end(key)
        return got

    def run(self, w_u8: np.ndarray, obj: str, package_id: str = "") -> dict:
        """One query on the working image u8[W, W, 3] (W = the package's working_size)."""
        r = self.runner
        t0 = time.perf_counter()
        W = Image.fromarray(np.ascontiguousarray(w_u8, dtype=np.uint8), "RGB")
        feats_w = r.encode_images(self.pixels(W))
        t1 = time.perf_counter()
        p1, p2 = self.prompts(obj, feats_w.shape[1])
        ans = {"package_id": package_id, "head": r.head, "detect_ids": [], "bbox": None, "crop": None,
               "actions": [], "grasp_ids": [], "grasp": None, "error": None, "timings_ms": {}}
        tm = ans["timings_ms"]

        def finish(t_last: float) -> dict:
            tm["total"] = (t_last - t0) * 1e3
            return ans

        try:
            new1, _ = r.greedy(p1, feats_w, TURN1_NEW_TOKENS, box_or_eos=True)
        except ValueError as e:  # non-finite values
            ans["error"] = {"kind": "bad_output", "message": f"turn 1: {e}"}
            t2 = time.perf_counter()
            tm.update(encode_image=(t1 - t0) * 1e3, detect=(t2 - t1) * 1e3)
            return finish(t2)
        ans["detect_ids"] = list(new1)
        t2 = time.perf_counter()
        tm.update(encode_image=(t1 - t0) * 1e3, detect=(t2 - t1) * 1e3)
        text1 = reference._decode_text(r.tokenizer, new1)
        locs = reference.decode_locs(text1, TURN1_NEW_TOKENS)
        if locs is None:
            ans["error"] = {"kind": "box_decode",
                            "message": f"turn 1 did not give exactly 4 numbers: ids {new1} -> {text1!r}"}
            return finish(time.perf_counter())
        box, err = reference.box_from_locs(locs)
        if box is None:
            ans["error"] = {"kind": "box_decode", "message": err}
            return finish(time.perf_counter())
        ans["bbox"] = list(box)
        region = reference.crop_region(box, W.width, W.height)
        ans["crop"] = list(region)
        feats_c = r.encode_images(self.pixels(W.crop(region)))
        t3 = time.perf_counter()
        feats2 = torch.cat([feats_w, feats_c], 0)  # slots 0-255 <- W, 256-511 <- crop (§4.1)
        try:
            if r.head == "mlp":
                a = r.actions(p2, feats2)
                ans["actions"] = [float(v) for v in a]
                ans["grasp"] = reference.decode_grasp_mlp(a)
            else:
                new2, _ = r.greedy(p2, feats2, LM_HEAD_NEW_TOKENS)
                ans["grasp_ids"] = list(new2)
                text2 = reference._decode_text(r.tokenizer, new2)
                nums = reference.decode_locs(text2, LM_HEAD_NEW_TOKENS)
                if nums is None:
                    ans["error"] = {"kind": "bad_output",
                                    "message": f"turn 2 did not give exactly 5 numbers: ids {new2} -> {text2!r}"}
                else:
                    ans["grasp"] = reference.decode_grasp_lm(nums)
        except ValueError as e:
            ans["error"] = {"kind": "bad_output", "message": f"turn 2: {e}"}
        t4 = time.perf_counter()
        tm.update(encode_crop=(t3 - t2) * 1e3, grasp=(t4 - t3) * 1e3)
        return finish(t4)


def answer_from_result(res: reference.QueryResult, package_id: str = "") -> dict:
    """The answer dict of a reference.run_query result (for comparing the two paths)."""
    err = None
    if res.error:
        err = {"kind": "box_decode" if res.bbox_px is None else "bad_output", "message": res.error}
    return {"package_id": package_id, "head": res.head, "detect_ids": list(res.detect_token_ids), "bbox": res.bbox_px,
            "crop": res.crop_px, "actions": list(res.actions or []), "grasp_ids": list(res.grasp_token_ids or []),
            "grasp": res.grasp, "error": err}


def check_against_reference(runner, image: Image.Image, obj: str) -> tuple[dict, dict]:
    """(fast answer, reference answer) for the frame `image`, without timings."""
    W = reference.working_image(image)
    fast = FastQuery(runner).run(np.asarray(W, dtype=np.uint8), obj)
    fast.pop("timings_ms")
    ref = answer_from_result(reference.run_query(runner, image, obj))
    return fast, ref
