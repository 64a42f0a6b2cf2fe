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

  python models/grounding_study.py --checkpoint models/trained/sees-fast \\
      --dataset data/eval-seen-300 --dataset data/eval-unseen-background-300 [--json rows.jsonl]
"""

from __future__ import annotations

import argparse
import collections
import json
import math
from pathlib import Path

import torch

from .reference import (ReferenceOptions, _decode_text, box_from_locs, decode_locs, load_reference, siglip_pixels,
                        turn1_ids)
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


def token_scores(tok: int, logits: torch.Tensor, loc0: int, loc_count: int) -> dict[str, float]:
    p = torch.softmax(logits.double(), 0)
    k = tok - loc0
    lo, hi = max(0, k - MASS_BINS), min(loc_count - 1, k + MASS_BINS)
    mass = float(p[loc0 + lo: loc0 + hi + 1].sum()) if 0 <= k < loc_count else 0.0
    return {"p": float(p[tok]), "mass": mass, "entropy": float(-(p * p.clamp_min(1e-300).log()).sum())}


def query_scores(toks: list[dict[str, float]]) -> dict[str, float]:
    """Higher is more confident for every score (entropy enters negated)."""
    return {"min p": min(t["p"] for t in toks), "min mass": min(t["mass"] for t in toks),
            "mass product": math.prod(t["mass"] for t in toks), "-max entropy": -max(t["entropy"] for t in toks)}


def scene(line: dict) -> str:
    return line.get("scene", line["image"])  # older sets have no scene field


def study(ckpt: Path, datasets: list[Path]) -> list[dict]:
    ref = load_reference(ckpt, ReferenceOptions())
    ids = ref.ids
    rows = []
    for ds in datasets:
        lines = [json.loads(x) for x in (ds / "labels.jsonl").read_text().splitlines() if x.strip()]
        by_scene = collections.defaultdict(list)
        for line in lines:
            by_scene[scene(line)].append(line)
        image, feats = None, None  # labels of one image are consecutive: encode it once
        for t, line in zip(read_labels_jsonl(ds), lines):
            if t.image != image:
                image, feats = t.image, ref.encode_images(siglip_pixels(t.working())[None])
            new, logits = ref.greedy(turn1_ids(ref.tokenizer, ids, line["object"], feats.shape[1]), feats, 4,
                                     box_or_eos=True)
            locs = decode_locs(_decode_text(ref.tokenizer, new), 4)
            box = box_from_locs(locs)[0] if locs else None
            others = [o["box"] for o in by_scene[scene(line)] if o["id"] != line["id"]]
            toks = [token_scores(k, lg, ids.loc0, ids.loc_count) for k, lg in zip(new, logits)]
            scores = query_scores(toks) if toks else {}
            if logits:  # the first step's odds of a box at all (models trained with --absent-ratio)
                scores["1 - p(eos)"] = 1.0 - float(torch.softmax(logits[0].double(), 0)[ids.eos])
            rows.append({"dataset": ds.name, "id": line["id"], "view": line.get("view"),
                         "class": classify(box, line["box"], others), "scores": scores or None})
    return rows


def thresholds(rows: list[dict], score: str) -> list[tuple[float, float, float | None]]:
    """For each allowed fraction of wrong boxes: (fraction, right boxes kept, threshold)."""
    rs = sorted((r["scores"][score], r["class"]) for r in rows if r["scores"] and r["class"] in ("right", "wrong"))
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
    for score in ("min p", "min mass", "mass product", "-max entropy", "1 - p(eos)"):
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
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = study(args.checkpoint, args.dataset)
    if args.json:
        args.json.write_text("".join(json.dumps(r) + "\n" for r in rows))
    print(report(rows))
