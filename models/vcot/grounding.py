"""Does the detect turn's own probability tell a wrong-object grounding from a right one?

A robot that grasps the wrong object is worse than one that refuses, so before graspd refuses
on "low confidence" the question is measured: every labelled object of graspd's datasets
(`graspd sim dataset`) is queried (turn 1 only, the HF reference), its box sorted into

  right: IoU >= 0.5 with the named object's box;
  wrong: IoU < 0.25 with it and >= 0.5 with another labelled object of the same scene;
  off:   neither (a box in between, on the table, on an unlabelled distractor),

and for each confidence score (below) the table says how many right boxes a threshold keeps
when it lets through at most half, a quarter, a tenth or none of the wrong ones. A score worth
refusing on keeps nearly every right box while it stops the wrong ones.

Scores, per detect token from its step's softmax: `p` the argmax token's probability; `mass`
the probability within +-16 `<loc>` bins of it (the model is trained on soft targets, so the
mass of a peak, not its top, is its confidence); `entropy`. A query's score is the least
confident of its 4 tokens (min p, min mass, max entropy) or the product of the masses; and
`1 - p(eos)`, the first step's odds of answering with a box at all, which a model trained with
absent-object prompts (train.py --absent-ratio) learns. Boxes are read with box_or_eos_token.

Second looks, slower (on every wrong box and a `--sample` share of the others):
  --crop-check  detect again in the zoom-in turn 2 sees (`crop IoU`) and in 208- and 300-px
                windows around the box (`window N IoU`); the score is the IoU of that box,
                mapped back, with the first;
  --name-check  rate the same box under the prompts of the names one word away (another kind,
                another colour): `name margin B` is the named prompt's log-likelihood of the box
                (each token's mass within +-B bins) minus the best rival's.

  python models/grounding_study.py --checkpoint models/trained/sees-fast \\
      --dataset data/eval-seen-300 --dataset data/eval-unseen-background-300 [--json rows.jsonl]
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import random
from pathlib import Path

import torch

from .reference import (ReferenceOptions, _decode_text, box_from_locs, crop_region, decode_locs, load_reference,
                        siglip_pixels, turn1_ids)
from .common import attn_bias, log
from .train_data import read_labels_jsonl

MASS_BINS = 16
KEEP_WRONG = (0.5, 0.25, 0.1, 0.0)


def iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - ix * iy
    return ix * iy / union if union > 0 else 0.0


def classify(box, named, others) -> str:
    if box is None:
        return "nobox"
    if iou(box, named) >= 0.5:
        return "right"
    if iou(box, named) < 0.25 and max((iou(box, o) for o in others), default=0.0) >= 0.5:
        return "wrong"
    return "off"


def loc_window(tok: int, bins: int, loc0: int, loc_count: int) -> slice:
    """The vocabulary rows of the `<loc>` tokens within +-bins of `tok`, clipped to the `<loc>` range."""
    k = tok - loc0
    return slice(loc0 + max(0, k - bins), loc0 + min(loc_count - 1, k + bins) + 1)


def token_scores(tok: int, logits: torch.Tensor, loc0: int, loc_count: int) -> dict[str, float]:
    p = torch.softmax(logits.double(), 0)
    in_locs = 0 <= tok - loc0 < loc_count
    mass = float(p[loc_window(tok, MASS_BINS, loc0, loc_count)].sum()) if in_locs else 0.0
    return {"p": float(p[tok]), "mass": mass, "entropy": float(-(p * p.clamp_min(1e-300).log()).sum())}


def query_scores(toks: list[dict[str, float]]) -> dict[str, float]:
    """Higher is more confident for every score (entropy enters negated)."""
    return {"min p": min(t["p"] for t in toks), "min mass": min(t["mass"] for t in toks),
            "mass product": math.prod(t["mass"] for t in toks), "-max entropy": -max(t["entropy"] for t in toks)}


def scene(line: dict) -> str:
    return line.get("scene", line["image"])  # older sets have no scene field


def detect(ref, obj: str, feats) -> tuple[list[int], list, tuple | None]:
    new, logits = ref.greedy(turn1_ids(ref.tokenizer, ref.ids, obj, feats.shape[1]), feats, 4, box_or_eos=True)
    locs = decode_locs(_decode_text(ref.tokenizer, new), 4)
    return new, logits, box_from_locs(locs)[0] if locs else None


def window(box, half: int, size: int) -> tuple[int, int, int, int]:
    """A square of side 2*half around the box's centre, shifted inside the image."""
    cx, cy = (box[0] + box[2]) // 2, (box[1] + box[3]) // 2
    l, t = min(max(0, cx - half), size - 2 * half), min(max(0, cy - half), size - 2 * half)
    return l, t, l + 2 * half, t + 2 * half


def crop_look(ref, working, box, obj: str, half: int | None = None) -> tuple | None:
    """Detect `obj` again in the zoom-in around `box` (the crop turn 2 sees, or a square window
    of side 2*half), mapped back to the working image: a second look at the object closer up."""
    l, t, r, b = crop_region(box, working.width, working.height) if half is None else window(box, half, working.width)
    feats = ref.encode_images(siglip_pixels(working.crop((l, t, r, b)))[None])
    _, _, cbox = detect(ref, obj, feats)
    if cbox is None:
        return None
    sx, sy = (r - l) / working.width, (b - t) / working.height  # crop boxes are in a 416-px frame
    return (l + cbox[0] * sx, t + cbox[1] * sy, l + cbox[2] * sx, t + cbox[3] * sy)


@torch.no_grad()
def forced_logprobs(ref, obj: str, feats, toks: list[int]) -> torch.Tensor:
    """Teacher-forced: log-softmax rows [4, V] of the detect prompt for `obj` followed by `toks`
    (one pass: the prompt bidirectional, the forced tokens causal, as greedy decodes them)."""
    m = ref.m
    prompt = turn1_ids(ref.tokenizer, ref.ids, obj, feats.shape[1])
    L = len(prompt)
    h = ref._embeds(prompt + toks[:-1], feats)
    n = h.shape[1]
    out = m.lm(inputs_embeds=h, position_ids=torch.arange(1, n + 1)[None],
               attention_mask=ref._mask(attn_bias(n, 0, L, ref.mask, m.dtype)), use_cache=False,
               logits_to_keep=len(toks))
    return torch.log_softmax(out.logits[0].double(), -1)


def box_loglik(ref, obj: str, feats, toks: list[int], bins: tuple[int, ...]) -> list[float]:
    """log P(box | "detect obj") for each width in `bins`: each token's probability mass within
    +-b `<loc>` bins of it (b = 0: the token's own probability)."""
    lp = forced_logprobs(ref, obj, feats, toks)
    loc0, n = ref.ids.loc0, ref.ids.loc_count
    out = []
    for b in bins:
        total = 0.0
        for row, t in zip(lp, toks):
            total += float(torch.logsumexp(row[loc_window(t, b, loc0, n)], 0))
        out.append(total)
    return out


def rivals(obj: str, kinds: list[str], colours: list[str]) -> list[str]:
    """The names one word away: another kind (same colour), another colour (same kind)."""
    words = obj.split()
    kind, colour = words[-1], " ".join(words[:-1])
    out = [f"{colour} {k}".strip() for k in kinds if k != kind]
    if colour:
        out += [f"{c} {kind}" for c in colours if c != colour]
    return out


def study(ckpt: Path, datasets: list[Path], crop_check: bool = False, name_check: bool = False,
          sample: float = 1.0, sink=None) -> list[dict]:
    """sample: the share of right and off boxes that get the (slow) second looks; wrong ones all do.
    sink: a file that gets each row as it is scored (a long study can be read while it runs)."""
    draw = random.Random(0)
    ref = load_reference(ckpt, ReferenceOptions())
    ids = ref.ids
    rows = []
    for ds in datasets:
        lines = [json.loads(x) for x in (ds / "labels.jsonl").read_text().splitlines() if x.strip()]
        by_scene = collections.defaultdict(list)
        for line in lines:
            by_scene[scene(line)].append(line)
        kinds = sorted({line["object"].split()[-1] for line in lines})
        colours = sorted({" ".join(line["object"].split()[:-1]) for line in lines} - {""})
        image, feats = None, None  # labels of one image are consecutive: encode it once
        for t, line in zip(read_labels_jsonl(ds), lines):
            if t.image != image:
                image, feats = t.image, ref.encode_images(siglip_pixels(t.working())[None])
            new, logits, box = detect(ref, line["object"], feats)
            others = [o["box"] for o in by_scene[scene(line)] if o["id"] != line["id"]]
            toks = [token_scores(k, lg, ids.loc0, ids.loc_count) for k, lg in zip(new, logits)]
            scores = query_scores(toks) if toks else {}
            if logits:  # the first step's odds of a box at all (models trained with --absent-ratio)
                scores["1 - p(eos)"] = 1.0 - float(torch.softmax(logits[0].double(), 0)[ids.eos])
            cls = classify(box, line["box"], others)
            slow = box is not None and (cls == "wrong" or draw.random() < sample)
            if name_check and slow and len(new) == 4:
                bins = (0, 8)
                own = box_loglik(ref, line["object"], feats, new, bins)
                alts = [box_loglik(ref, a, feats, new, bins) for a in rivals(line["object"], kinds, colours)]
                for i, b in enumerate(bins):
                    scores[f"name margin {b}"] = own[i] - max(a[i] for a in alts)
            if crop_check and slow:
                for name, half in (("crop IoU", None), ("window 208 IoU", 104), ("window 300 IoU", 150)):
                    cbox = crop_look(ref, t.working(), box, line["object"], half)
                    scores[name] = iou(box, cbox) if cbox else 0.0
            rows.append({"dataset": ds.name, "id": line["id"], "view": line.get("view"),
                         "class": cls, "scores": scores or None})
            if sink is not None:
                sink.write(json.dumps(rows[-1]) + "\n")
                sink.flush()
            if len(rows) % 100 == 0:
                log(f"{ds.name}: {len(rows)} queries")
    return rows


def thresholds(rows: list[dict], score: str) -> list[tuple[float, float, float | None]]:
    """For each allowed fraction of wrong boxes: (fraction, right boxes kept, threshold)."""
    rs = sorted((r["scores"][score], r["class"]) for r in rows
                if r["scores"] and score in r["scores"] and r["class"] in ("right", "wrong"))
    n_wrong = sum(c == "wrong" for _, c in rs)
    n_right = sum(c == "right" for _, c in rs)
    out = []
    for frac in KEEP_WRONG:
        wrong_left = n_wrong
        for i, (v, c) in enumerate(rs + [(None, None)]):  # refuse rs[:i]
            if wrong_left <= frac * n_wrong:
                kept = sum(cc == "right" for _, cc in rs[i:])
                out.append((frac, kept / n_right if n_right else float("nan"), v))
                break
            wrong_left -= c == "wrong"
    return out


def report(rows: list[dict]) -> str:
    counts = collections.Counter((r["dataset"], r["class"]) for r in rows)
    lines = ["| dataset | right | wrong | off | no box |", "|---|---|---|---|---|"]
    for ds in dict.fromkeys(r["dataset"] for r in rows):
        lines.append(f"| {ds} | " + " | ".join(str(counts[(ds, c)]) for c in ("right", "wrong", "off", "nobox")) + " |")
    lines += ["", "right boxes kept by the threshold that lets through at most this share of the wrong ones:", "",
              "| score | " + " | ".join(f"{f:.0%} of wrong" for f in KEEP_WRONG) + " |",
              "|---|" + "---|" * len(KEEP_WRONG)]
    for score in ("min p", "min mass", "mass product", "-max entropy", "1 - p(eos)", "crop IoU",
                  "window 208 IoU", "window 300 IoU", "name margin 0", "name margin 8"):
        if not any(r["scores"] and score in r["scores"] for r in rows):
            continue
        lines.append(f"| {score} | " + " | ".join(f"{kept:.0%}" for _, kept, _ in thresholds(rows, score)) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--dataset", type=Path, action="append", required=True, help="a graspd dataset folder (labels.jsonl)")
    ap.add_argument("--json", type=Path, help="also write one row per query here")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--sample", type=float, default=1.0,
                    help="share of right and off boxes given the slow checks (every wrong one is)")
    ap.add_argument("--name-check", action="store_true",
                    help="also score the box under the names one word away (name margin)")
    ap.add_argument("--crop-check", action="store_true", help="also score a second detect in the zoom-in (crop IoU)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    sink = open(args.json, "w") if args.json else None
    try:
        rows = study(args.checkpoint, args.dataset, args.crop_check, args.name_check, args.sample, sink)
    finally:
        if sink is not None:
            sink.close()
    print(report(rows))
