#!/usr/bin/env python3
"""A small synthetic dataset in the Grasp-Anything / VCoT-GraspSet layout (spec §8), for `graspd eval` tests.

    image/<scene>.jpg                     416x416 RGB: coloured shapes on a textured background
    mask/<scene>_<k>.npy                  bool [416,416] per object k (objects never overlap, so masks are exact)
    grasp_label_positive/<scene>_<k>.pt   float32 [N,6] (quality, x, y, w, h, theta_deg), torch.save, rows by
                                          descending quality; w = gripper opening along (cos t, sin t) in
                                          image coordinates (y down), h = jaw size, theta in [0,180)
    scene_description/<scene>.pkl         pickled (sentence, [object-name words])
    split/test.csv                        `<scene>_<k>,object,description`, no header

<scene> is a 64-hex-character hash like the real dataset's. The ground-truth grasps are
geometric: across the short side of bars and boxes (several along the long axis), across the
diameter of balls (several angles), across the body of cups.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import math
import pickle
import random
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw, ImageFilter

SIZE = 416
COLOURS = {"red": (205, 40, 40), "green": (40, 160, 60), "blue": (40, 70, 200), "yellow": (230, 200, 40),
           "orange": (235, 130, 30), "purple": (130, 60, 170), "black": (30, 30, 30), "white": (235, 235, 235)}
SHAPES = ("box", "ball", "pen", "cup", "plate")


@dataclass
class Obj:
    name: str
    colour: str
    mask: np.ndarray
    grasps: np.ndarray  # [N,6]


def _rot(cx: float, cy: float, dx: float, dy: float, a: float) -> tuple[float, float]:
    c, s = math.cos(a), math.sin(a)
    return cx + c * dx - s * dy, cy + s * dx + c * dy


def _rect(cx: float, cy: float, length: float, thick: float, a: float) -> list[tuple[float, float]]:
    return [_rot(cx, cy, sx * length / 2, sy * thick / 2, a) for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]


def _shape(kind: str, rng: random.Random, cx: float, cy: float) -> tuple[list, np.ndarray]:
    """Draw commands (for the image) and grasps [N,6] for one object centred at (cx, cy)."""
    a = rng.uniform(0, math.pi)
    deg = math.degrees(a)
    g: list[list[float]] = []
    if kind in ("box", "pen"):
        length = rng.uniform(60, 110) if kind == "box" else rng.uniform(80, 130)
        thick = rng.uniform(30, 55) if kind == "box" else rng.uniform(8, 14)
        draw = [("polygon", _rect(cx, cy, length, thick, a))]
        theta = (deg + 90) % 180  # the opening runs across the short side
        for i, t in enumerate((0.0, -0.25, 0.25)):
            x, y = _rot(cx, cy, t * length, 0, a)
            g.append([1.0 - 0.2 * i, x, y, thick + 16, 12 + thick / 4, theta])
    elif kind == "ball":
        r = rng.uniform(20, 40)
        draw = [("ellipse", (cx - r, cy - r, cx + r, cy + r))]
        for i, t in enumerate((0, 45, 90, 135)):
            g.append([1.0 - 0.1 * i, cx, cy, 2 * r + 14, r * 0.6, float(t)])
    elif kind == "plate":
        r = rng.uniform(40, 60)
        draw = [("ellipse", (cx - r, cy - r * 0.7, cx + r, cy + r * 0.7))]
        g.append([0.9, cx - r * 0.85, cy, 22, 16, 0.0])  # pinch the rim
        g.append([0.8, cx + r * 0.85, cy, 22, 16, 0.0])
    else:  # cup: body + handle on the right
        w, h = rng.uniform(40, 60), rng.uniform(50, 70)
        draw = [("rectangle", (cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)),
                ("ring", (cx + w / 2 - 6, cy - h / 5, cx + w / 2 + w / 3, cy + h / 5))]
        g.append([1.0, cx, cy, w + 16, 18, 0.0])
        g.append([0.7, cx, cy - h / 2 + 8, w + 16, 14, 0.0])
    return draw, np.asarray(g, dtype=np.float32)


def _paint(draw: ImageDraw.ImageDraw, cmds: list, fill) -> None:
    for kind, arg in cmds:
        if kind == "polygon":
            draw.polygon(arg, fill=fill)
        elif kind == "ellipse":
            draw.ellipse(arg, fill=fill)
        elif kind == "rectangle":
            draw.rectangle(arg, fill=fill)
        elif kind == "ring":
            draw.ellipse(arg, outline=fill, width=6)


def make_scene(rng: random.Random, max_objects: int) -> tuple[Image.Image, list[Obj]]:
    bg = tuple(rng.randint(90, 200) for _ in range(3))
    img = Image.new("RGB", (SIZE, SIZE), bg)
    d = ImageDraw.Draw(img)
    for _ in range(25):  # texture so the background is not flat
        y = rng.randint(0, SIZE)
        d.line((0, y, SIZE, y + rng.randint(-30, 30)), fill=tuple(max(0, c - rng.randint(5, 25)) for c in bg), width=2)
    occupied = np.zeros((SIZE, SIZE), bool)
    objs: list[Obj] = []
    for _ in range(rng.randint(1, max_objects)):
        for _attempt in range(30):
            kind = rng.choice(SHAPES)
            colour = rng.choice([c for c in COLOURS if all(o.colour != c for o in objs)])
            cx, cy = rng.uniform(80, SIZE - 80), rng.uniform(80, SIZE - 80)
            cmds, grasps = _shape(kind, rng, cx, cy)
            m_img = Image.new("L", (SIZE, SIZE), 0)
            _paint(ImageDraw.Draw(m_img), cmds, 255)
            mask = np.asarray(m_img) > 127
            grown = np.asarray(m_img.filter(ImageFilter.MaxFilter(9))) > 0  # keep a gap between objects
            if mask.sum() < 400 or (grown & occupied).any():  # VCoT drops masks under 400 px (§8.2)
                continue
            occupied |= grown
            _paint(d, cmds, COLOURS[colour])
            objs.append(Obj(kind, colour, mask, grasps))
            break
    return img.filter(ImageFilter.GaussianBlur(0.5)), objs


def generate(out: Path, scenes: int, seed: int, max_objects: int = 3) -> int:
    """Write the dataset; returns the number of objects (split rows). Deterministic in (scenes, seed)."""
    rng = random.Random(seed)
    for sub in ("image", "mask", "grasp_label_positive", "scene_description", "split"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    rows: list[tuple[str, str, str]] = []
    for i in range(scenes):
        scene = hashlib.sha256(f"graspd-synthetic-{seed}-{i}".encode()).hexdigest()
        img, objs = make_scene(rng, max_objects)
        img.save(out / "image" / f"{scene}.jpg", quality=95)
        parts = [f"a {o.colour} {o.name}" for o in objs]
        sentence = (", ".join(parts[:-1]) + " and " + parts[-1] if len(parts) > 1 else parts[0]) + " on a table"
        sentence = sentence.replace(",", "")  # keep the CSV free of quoting
        with open(out / "scene_description" / f"{scene}.pkl", "wb") as f:
            pickle.dump((sentence, [o.name for o in objs]), f)
        for k, o in enumerate(objs):
            gid = f"{scene}_{k}"
            np.save(out / "mask" / f"{gid}.npy", o.mask)
            torch.save(torch.from_numpy(o.grasps), out / "grasp_label_positive" / f"{gid}.pt")
            rows.append((gid, o.name, sentence))
    with open(out / "split" / "test.csv", "w", newline="") as f:
        csv.writer(f).writerows(rows)
    return len(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--max-objects", type=int, default=3)
    args = ap.parse_args()
    n = generate(args.out, args.scenes, args.seed, args.max_objects)
    print(f"{args.out}: {args.scenes} scenes, {n} objects; split/test.csv")


if __name__ == "__main__":
    main()
