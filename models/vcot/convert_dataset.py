#!/usr/bin/env python3
"""Convert a Grasp-Anything-layout folder's PyTorch/NumPy labels into one Rust-friendly JSONL file.

`graspd eval` reads the dataset's images and split CSVs itself, but the labels are PyTorch pickles
(`grasp_label_positive/<id>.pt`) and NumPy arrays (`mask/<id>.npy`). This script reads them once
and writes DATASET/labels.jsonl (or --out), one line per grasp id, sorted by id:

    {"id": "<scene>_<k>", "scene": "<scene>", "image": "image/<scene>.jpg",
     "grasps": [[quality, x, y, w, h, theta_deg], ...],   # all rows, file order (row 0 = VCoT's train target)
     "bbox": [x_min, y_min, x_max, y_max] | null,          # inclusive mask extent (spec §2.4), null if no mask/empty
     "mask_pixels": int | null}

Idempotent: the output is a pure function of the inputs (sorted, fixed float formatting) and is
written to a temporary file then renamed, so an interrupted run never leaves a half file, and a
rerun on the same folder gives a byte-identical file. `--split CSV` converts only the ids a split
needs (the full Grasp-Anything set has ~1M label files; a VCoT test split has 3000 rows).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch


def read_grasps(path: Path) -> list[list[float]]:
    """N x 6 rows (quality, x, y, w, h, theta_deg). Accepts a tensor or array, as torch.save wrote it."""
    obj = torch.load(path, map_location="cpu", weights_only=True)
    t = torch.as_tensor(obj, dtype=torch.float64)
    if t.ndim == 1 and t.numel() == 6:
        t = t[None]
    if t.ndim != 2 or t.shape[1] != 6:
        raise ValueError(f"{path}: expected an N x 6 tensor (quality, x, y, w, h, theta), got shape {tuple(t.shape)}")
    return [[round(float(v), 6) for v in row] for row in t.tolist()]


def mask_box(path: Path) -> tuple[list[int] | None, int]:
    m = np.load(path)
    if m.ndim != 2:
        raise ValueError(f"{path}: expected a 2-D boolean mask, got shape {m.shape}")
    ys, xs = np.nonzero(m)
    if len(xs) == 0:
        return None, 0
    return [int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())], int(len(xs))


def split_ids(path: Path) -> list[str]:
    with open(path, newline="") as f:
        return [row[0] for row in csv.reader(f) if row]


def convert(dataset: Path, out: Path, ids: list[str] | None) -> int:
    labels = dataset / "grasp_label_positive"
    if not labels.is_dir():
        raise SystemExit(f"{dataset}: no grasp_label_positive/ folder (is this a Grasp-Anything dataset?)")
    if ids is None:
        ids = [p.stem for p in labels.glob("*.pt")]
    ids = sorted(set(ids))
    tmp = out.with_name(out.name + ".tmp")
    t0 = time.perf_counter()
    missing = 0
    with open(tmp, "w") as f:
        for i, gid in enumerate(ids):
            pt = labels / f"{gid}.pt"
            if not pt.exists():
                missing += 1
                continue
            scene = gid.rsplit("_", 1)[0]
            mask = dataset / "mask" / f"{gid}.npy"
            bbox, npx = mask_box(mask) if mask.exists() else (None, None)
            rec = {"id": gid, "scene": scene, "image": f"image/{scene}.jpg", "grasps": read_grasps(pt),
                   "bbox": bbox, "mask_pixels": npx}
            f.write(json.dumps(rec, separators=(",", ":")) + "\n")
            if (i + 1) % 500 == 0 or i + 1 == len(ids):
                rate = (i + 1) / max(time.perf_counter() - t0, 1e-9)
                print(f"\r  {i + 1}/{len(ids)} ({rate:.0f}/s, ETA {(len(ids) - i - 1) / rate:.0f} s)",
                      end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    os.replace(tmp, out)
    if missing:
        print(f"warning: {missing} ids have no grasp_label_positive/<id>.pt", file=sys.stderr)
    return len(ids) - missing


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path, help="folder with image/, grasp_label_positive/, mask/")
    ap.add_argument("--out", type=Path, help="output JSONL (default DATASET/labels.jsonl)")
    ap.add_argument("--split", type=Path, action="append", help="only the ids in this split CSV (repeatable)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    ids = None
    if args.split:
        ids = [i for s in args.split for i in split_ids(s)]
    out = args.out or args.dataset / "labels.jsonl"
    n = convert(args.dataset, out, ids)
    print(f"{out}: {n} labelled objects")


if __name__ == "__main__":
    main()
