#!/usr/bin/env python3
"""Reference VCoT-Grasp query in Python, on transformers' own SigLIP and Gemma2 modules.

This is the ground truth the Rust runtime and the TorchScript export are compared against. It
follows the VCoT reference note (docs/spec/vcot-inference.md) step by step:

  0. working image W: top-left square crop, PIL BICUBIC resize to 416 (§1 step 0)
  1. turn 1: `<image>`x256 `<bos>` "detect {obj}" "\\n", greedy exactly 4 tokens with a KV cache,
     1-based positions, prefix-bidirectional mask (§2, §6.2-6.4)
  2. box decode with strict validation (§2.4)
  3. zoom-in crop (§3)
  4. turn 2: `<image>`x512 (W, crop) `<bos>` "grasp the {obj}" [`<action>`x22] "\\n" (§4.1)
  5. MLP head decode (§4.3) or LM head greedy 5 tokens (§4.4)

The model runs through `Runner` objects: `HFRunner` calls Gemma2ForCausalLM's own forward (with a
DynamicCache); `TorchScriptRunner` (in runner.py) drives an exported model package through exactly
the interface the Rust runtime uses. The pipeline logic here is shared by both.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from PIL import Image

from .common import (
    ANGLE_BINS, IMAGE_MEAN, IMAGE_SIZE, IMAGE_STD, LM_HEAD_NEW_TOKENS, LOC_COUNT, MASK_MODES, NUM_ACTION_TOKENS,
    NUM_IMAGE_TOKENS, TURN1_NEW_TOKENS, WORKING_SIZE, ATTENTION_MODES, TokenIds, VCoTModel, attn_bias,
    box_or_eos_token, dtype_from_name, load_checkpoint,
)
from .runner import TorchScriptRunner

MIN_HALF_SIZE = 50  # §3 crop constants
EDGE_EXPAND = 15


# --- Images (§1 step 0, §5) --------------------------------------------------------------------
def working_image(img: Image.Image) -> Image.Image:
    """416x416 RGB working image: top-left square crop to the shorter side, then BICUBIC resize.

    The input is converted to RGB first (the processor is fed RGB; a PNG may be RGBA or L).
    """
    img = img.convert("RGB")
    m = min(img.width, img.height)
    if img.width != img.height:
        img = img.crop((0, 0, m, m))
    if m != WORKING_SIZE:
        img = img.resize((WORKING_SIZE, WORKING_SIZE), Image.Resampling.BICUBIC)
    return img


def siglip_resize(img: Image.Image) -> np.ndarray:
    """siglip_pixels' first step: PIL BICUBIC to 224x224, u8[224,224,3] (train.py caches these bytes)."""
    return np.asarray(img.convert("RGB").resize((IMAGE_SIZE, IMAGE_SIZE), Image.Resampling.BICUBIC), dtype=np.uint8)


def siglip_pixels(img: Image.Image) -> torch.Tensor:
    """SiglipImageProcessor as configured for PaliGemma-224 (§5): PIL BICUBIC to 224x224,
    x/255 in float64 then float32, (x-0.5)/0.5 in float32, NCHW. Returns f32[3,224,224]."""
    x = (siglip_resize(img).astype(np.float64) * (1 / 255)).astype(np.float32)
    x = (x - np.asarray(IMAGE_MEAN, np.float32)) / np.asarray(IMAGE_STD, np.float32)
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))


# --- Box and crop (§2.4, §3) --------------------------------------------------------------------
def decode_locs(text: str, count: int) -> list[int] | None:
    """Every run of digits in the decoded text; exactly `count` are required (§2.4 steps 1-3)."""
    nums = [int(s) for s in re.findall(r"\d+", text)]
    return nums if len(nums) == count else None


def box_from_locs(locs: list[int]) -> tuple[tuple[int, int, int, int] | None, str | None]:
    """(y1,x1,y2,x2) loc numbers -> pixel box (x1,y1,x2,y2), or an error (§2.4 steps 4-6)."""
    y1, x1, y2, x2 = locs
    if not (y2 > y1 and x2 > x1):
        return None, f"degenerate box: locs (y1,x1,y2,x2)={tuple(locs)} need y2>y1 and x2>x1"
    px = [int(n / 1023 * WORKING_SIZE) for n in (y1, x1, y2, x2)]  # float64, truncation
    return (px[1], px[0], px[3], px[2]), None


def crop_region(box: tuple[int, int, int, int], width: int = WORKING_SIZE,
                height: int = WORKING_SIZE) -> tuple[int, int, int, int]:
    """VCoT's `crop_bbox` (§3), integer arithmetic exactly as the spec states. PIL box (l,t,r,b)."""
    x1, y1, x2, y2 = box
    if x1 + y1 + x2 + y2 < 5:  # the normalised-box heuristic
        s = max(width, height)
        x1, y1, x2, y2 = x1 * s, y1 * s, x2 * s, y2 * s
    if width > height:
        o = (width - height) // 2
        y1, y2 = max(0, y1 - o), max(0, y2 - o)
    else:
        o = (height - width) // 2
        x1, x2 = max(0, x1 - o), max(0, x2 - o)
    cx, cy = (x1 + x2) // 2, (y1 + y2) // 2
    half = max(max((x2 - x1) // 2, (y2 - y1) // 2) + EDGE_EXPAND, MIN_HALF_SIZE)
    if cx - half < 0:
        cx += half - cx
    if cy - half < 0:
        cy += half - cy
    if cx + half > width:
        cx -= cx + half - width
    if cy + half > height:
        cy -= cy + half - height
    return max(0, cx - half), max(0, cy - half), min(width, cx + half), min(height, cy + half)


# --- Prompts (§2.1, §4.1, §4.4) -----------------------------------------------------------------
def encode_text(model_tok, text: str) -> list[int]:
    return model_tok.encode(text, add_special_tokens=False).ids


def turn1_ids(tok, ids: TokenIds, obj: str, n_img: int = NUM_IMAGE_TOKENS) -> list[int]:
    """[image]*256 + [bos] + encode("detect {obj}") + [newline], checked against tokenizing the
    processor's literal string "<image>"*256 + "<bos>" + "detect {obj}" + "\\n". n_img: the
    checkpoint's image tokens per image (256 for PaliGemma-224; a small preset may have fewer)."""
    built = [ids.image] * n_img + [ids.bos] + encode_text(tok, f"detect {obj}") + [ids.newline]
    literal = encode_text(tok, "<image>" * n_img + "<bos>" + f"detect {obj}" + "\n")
    if built != literal:
        raise AssertionError(f"turn-1 ids built piecewise differ from the literal prompt: {built[n_img:]} vs {literal[n_img:]}")
    return built


def turn2_ids(tok, ids: TokenIds, obj: str, head: str, n_img: int = NUM_IMAGE_TOKENS) -> list[int]:
    actions = [ids.action] * NUM_ACTION_TOKENS if head == "mlp" else []
    built = [ids.image] * (2 * n_img) + [ids.bos] + encode_text(tok, f"grasp the {obj}") + actions + [ids.newline]
    literal = encode_text(tok, "<image>" * (2 * n_img) + "<bos>" + f"grasp the {obj}"
                          + "<action>" * len(actions) + "\n")
    if built != literal:
        raise AssertionError(f"turn-2 ids built piecewise differ from the literal prompt: {built[2 * n_img:]} vs {literal[2 * n_img:]}")
    return built


# --- Model runners ------------------------------------------------------------------------------
class Runner(Protocol):
    """What the pipeline needs from a model. All tensors float32 at this boundary."""

    head: str
    ids: TokenIds
    tokenizer: object
    mask: str

    def encode_images(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """f32[N,3,224,224] -> f32[N,256,D] rows for the `<image>` slots (projector output / sqrt(D))."""

    def greedy(self, ids: list[int], image_feats: torch.Tensor, n_new: int,
               box_or_eos: bool = False) -> tuple[list[int], list[torch.Tensor]]:
        """Greedy decode up to n_new tokens (stopping at eos); returns ids and each step's logits [V].
        box_or_eos (turn 1): a first `<eos>` stands only if it outweighs every `<loc>` together
        (box_or_eos_token)."""

    def actions(self, ids: list[int], image_feats: torch.Tensor) -> torch.Tensor:
        """One forward; the action head at the `<action>` positions -> [22] in the model's dtype (decoded in it, §4.3)."""


@dataclass
class ReferenceOptions:
    mask: str = "prefix_bidirectional"  # §6.4 default: what the reference eval ran
    attn_softcap: float | None = None  # SDPA skipped it in the reference eval (§6.4)
    dtype: str = "fp32"
    head: str | None = None  # override config's arch_config.action_head (mlp | lm | lm_new)
    attention: str | None = None  # None: SDPA (the released model's inference, §6.4), eager with a soft-cap
    tokenizer: Path | None = None  # PaliGemma2's tokenizer folder, for checkpoints without one
    adapter: Path | None = None  # PEFT LoRA adapter folder, merged on load


class HFRunner:
    """Runs transformers' Gemma2ForCausalLM forward (eager attention, DynamicCache) on merged embeds."""

    def __init__(self, model: VCoTModel, mask: str) -> None:
        self.m = model
        self.head = model.head
        self.ids = model.ids
        self.tokenizer = model.tokenizer
        self.mask = mask
        self.layer_types = model.lm.config.layer_types

    @torch.no_grad()
    def encode_images(self, pixel_values: torch.Tensor) -> torch.Tensor:
        m = self.m
        feats = m.vision(pixel_values.to(m.dtype)).last_hidden_state
        feats = m.projector(feats) / (m.hidden_size ** 0.5)  # §6.2 step 2 (VCoT divides in model dtype)
        return feats.float()

    def _embeds(self, ids: list[int], image_feats: torch.Tensor) -> torch.Tensor:
        """§6.2: raw embedding rows, `<image>` rows replaced in order, then x sqrt(D) (in 4.48 Gemma2Model
        scaled inputs_embeds; in transformers 5 the scale moved into embed_tokens, so do it here)."""
        m = self.m
        t = torch.tensor([ids])
        e = torch.nn.functional.embedding(t, m.lm.model.embed_tokens.weight)
        slots = (t[0] == self.ids.image).nonzero().squeeze(1)
        flat = image_feats.to(m.dtype).reshape(-1, image_feats.shape[-1])
        if len(slots) != flat.shape[0]:
            raise ValueError(f"{len(slots)} <image> slots but {flat.shape[0]} image feature rows")
        e[0, slots] = flat
        return e * m.normalizer()

    def _mask(self, bias: torch.Tensor) -> dict[str, torch.Tensor]:
        return {lt: bias for lt in set(self.layer_types)}

    @torch.no_grad()
    def greedy(self, ids: list[int], image_feats: torch.Tensor, n_new: int,
               box_or_eos: bool = False) -> tuple[list[int], list[torch.Tensor]]:
        from transformers import DynamicCache

        m = self.m
        L = len(ids)
        cache = DynamicCache(config=m.lm.config)
        h = self._embeds(ids, image_feats)
        pos = torch.arange(1, L + 1)[None]  # PaliGemma positions are 1-based (§6.2 step 5)
        bias = attn_bias(L, 0, L, self.mask, m.dtype)
        out_ids: list[int] = []
        step_logits: list[torch.Tensor] = []
        for step in range(n_new):
            out = m.lm(inputs_embeds=h, position_ids=pos, attention_mask=self._mask(bias), cache=cache,
                       use_cache=True, logits_to_keep=1)
            cache = out.cache
            logits = out.logits[0, -1].float()
            nxt = int(torch.argmax(logits))
            if step == 0 and box_or_eos and nxt == self.ids.eos:
                nxt = box_or_eos_token(logits, self.ids)
            out_ids.append(nxt)
            step_logits.append(logits)
            if nxt == self.ids.eos:  # generate() stops at eos; the query then fails (§2.3)
                break
            P = L + step
            h = torch.nn.functional.embedding(torch.tensor([[nxt]]), m.lm.model.embed_tokens.weight) * m.normalizer()
            pos = torch.tensor([[P + 1]])
            bias = attn_bias(1, P, L, self.mask, m.dtype)
        return out_ids, step_logits

    @torch.no_grad()
    def actions(self, ids: list[int], image_feats: torch.Tensor) -> torch.Tensor:
        m = self.m
        L = len(ids)
        h = self._embeds(ids, image_feats)
        out = m.lm.model(inputs_embeds=h, position_ids=torch.arange(1, L + 1)[None],
                         attention_mask=self._mask(attn_bias(L, 0, L, self.mask, m.dtype)), use_cache=False)
        hidden = out.last_hidden_state[0]  # after the final RMSNorm, = hidden_states[-1] in 4.48 (§4.2)
        where = (torch.tensor(ids) == self.ids.action).nonzero().squeeze(1)
        # In the model's dtype, as TorchScriptRunner returns a package's: the grasp is decoded by
        # multiplying in that dtype (§4.3), and a bf16 model decoded in f32 is a pixel off at times.
        return m.action_head(hidden[where])


# --- The query ----------------------------------------------------------------------------------
@dataclass
class QueryResult:
    """One query's outcome in the shape of `graspd infer --json` plus the intermediate ids."""

    ok: bool
    head: str
    object: str
    error: str | None = None
    turn1_prompt_ids: list[int] = field(default_factory=list)
    detect_token_ids: list[int] = field(default_factory=list)
    bbox_px: list[int] | None = None
    crop_px: list[int] | None = None
    turn2_prompt_ids: list[int] | None = None
    actions: list[float] | None = None
    grasp_token_ids: list[int] | None = None
    grasp: dict | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    tensors: dict[str, torch.Tensor] = field(default_factory=dict, repr=False)

    def to_json(self) -> dict:
        d = asdict(self)
        d.pop("tensors")
        if self.head == "mlp":
            d.pop("grasp_token_ids")
        else:
            d.pop("actions")
        return d


def decode_grasp_mlp(a: torch.Tensor) -> dict:
    """§4.3 as the official `generate_postprocess` computes it, in the actions' own dtype:
    `actions[4] = argmax(actions[4:])`, then `int(g * 416)` per 0-d tensor (the product rounded to
    the dtype, then truncated) and `float(actions[4] * 180 / 18)` (two dtype roundings). In bf16
    this differs from an f64 product by a pixel on a large share of values."""
    t = a.clone()
    t[4] = torch.argmax(t[4:4 + ANGLE_BINS])
    px = [int(v * WORKING_SIZE) for v in t[:4]]
    return {"x": px[0], "y": px[1], "w": px[2], "h": px[3], "theta_deg": float(t[4] * 180 / ANGLE_BINS)}


def decode_grasp_lm(nums: list[int]) -> dict:
    """§4.4: v = n/1023; x,y,w,h = trunc(v*416); theta = v*180 (float degrees)."""
    v = [n / 1023 for n in nums]
    return {"x": int(v[0] * WORKING_SIZE), "y": int(v[1] * WORKING_SIZE), "w": int(v[2] * WORKING_SIZE),
            "h": int(v[3] * WORKING_SIZE), "theta_deg": v[4] * 180}


def _decode_text(tok, ids: list[int]) -> str:
    return tok.decode(ids, skip_special_tokens=False)


def run_query(runner: Runner, image: Path | Image.Image, obj: str) -> QueryResult:
    """The whole VCoT query (§1). Failures (no 4 numbers, degenerate box, no 5 numbers) are results."""
    t0 = time.perf_counter()
    tok, ids = runner.tokenizer, runner.ids
    res = QueryResult(ok=False, head=runner.head, object=obj)
    img = Image.open(image) if isinstance(image, (str, Path)) else image
    W = working_image(img)
    pv_w = siglip_pixels(W)[None]
    feats_w = runner.encode_images(pv_w)
    res.tensors.update(pixel_values_w=pv_w, image_features_w=feats_w)
    t1 = time.perf_counter()

    p1 = turn1_ids(tok, ids, obj, feats_w.shape[1])
    res.turn1_prompt_ids = p1
    new1, logits1 = runner.greedy(p1, feats_w, TURN1_NEW_TOKENS, box_or_eos=True)
    res.detect_token_ids = new1
    if logits1:  # a runner may skip the full head (TorchScriptRunner(keep_logits=False))
        res.tensors["turn1_step_logits"] = torch.stack(logits1)
    t2 = time.perf_counter()
    res.timings_ms.update(encode_w=(t1 - t0) * 1e3, turn1=(t2 - t1) * 1e3)
    locs = decode_locs(_decode_text(tok, new1), TURN1_NEW_TOKENS)
    if locs is None:
        res.error = f"turn 1 did not give exactly 4 numbers: ids {new1} -> {_decode_text(tok, new1)!r}"
        return res
    box, err = box_from_locs(locs)
    if box is None:
        res.error = err
        return res
    res.bbox_px = list(box)
    region = crop_region(box, W.width, W.height)
    res.crop_px = list(region)
    pv_c = siglip_pixels(W.crop(region))[None]
    feats_c = runner.encode_images(pv_c)
    res.tensors.update(pixel_values_crop=pv_c, image_features_crop=feats_c)
    t3 = time.perf_counter()

    p2 = turn2_ids(tok, ids, obj, runner.head, feats_w.shape[1])
    res.turn2_prompt_ids = p2
    feats2 = torch.cat([feats_w, feats_c], 0)  # slots 0-255 <- W, 256-511 <- crop (§4.1)
    if runner.head == "mlp":
        a = runner.actions(p2, feats2)
        res.actions = [float(v) for v in a]
        res.tensors["actions"] = a
        res.grasp = decode_grasp_mlp(a)
        res.ok = True
    else:
        new2, logits2 = runner.greedy(p2, feats2, LM_HEAD_NEW_TOKENS)
        res.grasp_token_ids = new2
        if logits2:
            res.tensors["turn2_step_logits"] = torch.stack(logits2)
        nums = decode_locs(_decode_text(tok, new2), LM_HEAD_NEW_TOKENS)
        if nums is None:
            res.error = f"turn 2 did not give exactly 5 numbers: ids {new2} -> {_decode_text(tok, new2)!r}"
        else:
            res.grasp = decode_grasp_lm(nums)
            res.ok = True
    t4 = time.perf_counter()
    res.timings_ms.update(encode_crop=(t3 - t2) * 1e3, turn2=(t4 - t3) * 1e3, total=(t4 - t0) * 1e3)
    return res


def load_reference(ckpt: Path, opts: ReferenceOptions) -> HFRunner:
    model = load_checkpoint(ckpt, dtype_from_name(opts.dtype), opts.head, opts.attn_softcap, attention=opts.attention,
                            tokenizer_dir=opts.tokenizer, adapter_dir=opts.adapter)
    return HFRunner(model, opts.mask)


def dump(res: QueryResult, out: Path, name: str = "query") -> None:
    """Intermediate tensors (safetensors) + the JSON summary, for Rust parity tests."""
    from safetensors.torch import save_file

    out.mkdir(parents=True, exist_ok=True)
    t = dict(res.tensors)
    t["turn1_prompt_ids"] = torch.tensor(res.turn1_prompt_ids, dtype=torch.int64)
    t["turn1_ids"] = torch.tensor(res.detect_token_ids, dtype=torch.int64)
    if res.turn2_prompt_ids is not None:
        t["turn2_prompt_ids"] = torch.tensor(res.turn2_prompt_ids, dtype=torch.int64)
    if res.grasp_token_ids is not None:
        t["turn2_ids"] = torch.tensor(res.grasp_token_ids, dtype=torch.int64)
    save_file({k: v.contiguous() for k, v in t.items()}, str(out / f"{name}.safetensors"))
    (out / f"{name}.json").write_text(json.dumps(res.to_json(), indent=1) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=Path, help="VCoT checkpoint folder (HF reference forward)")
    src.add_argument("--package", type=Path, help="exported model package: run the same pipeline through its "
                                                  "TorchScript modules (what the Rust runtime does)")
    ap.add_argument("--image", type=Path, required=True)
    ap.add_argument("--object", required=True)
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    ap.add_argument("--dump", type=Path, help="write intermediate tensors + JSON summary to this folder")
    ap.add_argument("--mask", choices=MASK_MODES, default="prefix_bidirectional")
    ap.add_argument("--attn-softcap", type=float, default=None, help="e.g. 50 (eager/FA2 training); default off")
    ap.add_argument("--dtype", choices=["fp32", "bf16"], default="fp32")
    ap.add_argument("--head", choices=["mlp", "lm", "lm_new"])
    ap.add_argument("--tokenizer", type=Path, help="PaliGemma2's tokenizer folder (checkpoints without tokenizer.json)")
    ap.add_argument("--adapter", type=Path, help="PEFT LoRA adapter folder, merged on load")
    ap.add_argument("--attention", choices=ATTENTION_MODES, default=None,
                    help="HF attention backend (sdpa: the released model's inference; eager: needed for --attn-softcap)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=1, help="run the query N times; timings are the median")
    ap.add_argument("--serve", action="store_true",
                    help="load once, then run the query once per line read from stdin and print its timings "
                         "as one JSON line (benches/vcot.rs interleaves these runs with its own)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    t = time.perf_counter()
    if args.package:
        runner = TorchScriptRunner(args.package, keep_logits=args.dump is not None)
    else:
        opts = ReferenceOptions(args.mask, args.attn_softcap, args.dtype, args.head, args.attention, args.tokenizer,
                                args.adapter)
        runner = load_reference(args.checkpoint, opts)
    load_ms = (time.perf_counter() - t) * 1e3
    image = Image.open(args.image)
    image.load()
    if args.serve:
        print(json.dumps({"ready": True, "load_ms": load_ms}), flush=True)
        for _ in sys.stdin:
            r = run_query(runner, image, args.object)
            print(json.dumps({"ok": r.ok, "timings_ms": r.timings_ms}), flush=True)
        return
    runs = [run_query(runner, image, args.object) for _ in range(max(1, args.repeat))]
    res = runs[-1]
    res.timings_ms = {k: float(np.median([r.timings_ms.get(k, 0.0) for r in runs])) for k in res.timings_ms}
    res.timings_ms["load"] = load_ms
    res.timings_ms["runs"] = len(runs)
    if args.dump:
        dump(res, args.dump)
    if args.json:
        print(json.dumps(res.to_json()))
    else:
        print(f"head={res.head} detect ids={res.detect_token_ids} box={res.bbox_px} crop={res.crop_px}")
        print(f"grasp={res.grasp}" if res.ok else f"FAILED: {res.error}")
        print("timings_ms=" + ", ".join(f"{k}={v:.1f}" for k, v in res.timings_ms.items()))
    sys.exit(0 if res.ok else 2)


if __name__ == "__main__":
    main()
