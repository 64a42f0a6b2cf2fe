#!/usr/bin/env python3
"""JPEG test cases with Pillow's own decode of each, for graspd's Pillow-exactness test.

The official VCoT-Grasp code reads images with PIL, so graspd must decode a JPEG to PIL's pixels
exactly (libjpeg-turbo, islow IDCT, fancy upsampling). This writes, under OUT:

  <case>.jpg       encoded by Pillow (several chroma subsamplings, qualities, sizes, progressive)
  <case>.png       Pillow's decode of <case>.jpg, ``Image.open(jpg).convert("RGB")`` (lossless)
  cmyk.jpg         a CMYK JPEG (graspd refuses it)
  cases.json       [{"case", "jpg", "png", "subsampling", "quality", "mode", "progressive"}]

Content: the synthetic tabletop scene plus per-pixel noise (strong chroma edges and texture, so
an IDCT or upsampling difference shows), at 416x416 (Grasp-Anything's size) and at odd sizes
(partial MCUs at the right and bottom edges). Deterministic for a given Pillow.
Usage: make_jpeg_cases.py OUT
"""

from __future__ import annotations

import json
import random
import sys
from pathlib import Path

from PIL import Image, ImageFile

from .scene import tabletop_scene

# Pillow's `subsampling`: 0 = 4:4:4, 1 = 4:2:2, 2 = 4:2:0.
SUBSAMPLING = {"444": 0, "422": 1, "420": 2}


def textured(size: tuple[int, int], seed: int) -> Image.Image:
    img = tabletop_scene(seed=seed, size=size).convert("RGB")
    rng = random.Random(seed)
    px = img.load()
    w, h = size
    for y in range(h):
        for x in range(w):
            if rng.random() < 0.15:
                px[x, y] = tuple(rng.randrange(256) for _ in range(3))
    return img


def write_cases(out: Path) -> list[dict]:
    out.mkdir(parents=True, exist_ok=True)
    # Progressive encoding of noisy content overruns Pillow's default output block ("Suspension
    # not allowed here"): give the encoder room for the whole file.
    ImageFile.MAXBLOCK = 1 << 24
    sources = {"416": textured((416, 416), 1), "odd": textured((101, 77), 2)}
    cases = []
    plan = [(src, sub, q, "RGB", False) for src in sources for sub in SUBSAMPLING for q in (50, 75, 95)]
    plan += [("416", sub, 90, "RGB", True) for sub in ("420", "444")]
    plan += [(src, "gray", q, "L", False) for src in sources for q in (60, 95)]
    for src, sub, q, mode, progressive in plan:
        name = f"{src}_{sub}_q{q}{'_prog' if progressive else ''}"
        img = sources[src].convert(mode)
        kw = {"quality": q, "progressive": progressive}
        if mode == "RGB":
            kw["subsampling"] = SUBSAMPLING[sub]
        img.save(out / f"{name}.jpg", "JPEG", **kw)
        Image.open(out / f"{name}.jpg").convert("RGB").save(out / f"{name}.png")
        cases.append({"case": name, "jpg": f"{name}.jpg", "png": f"{name}.png", "subsampling": sub,
                      "quality": q, "mode": mode, "progressive": progressive})
    # Not a case: a CMYK JPEG, which graspd refuses (no RGB conversion that matches PIL's).
    sources["odd"].convert("CMYK").save(out / "cmyk.jpg", "JPEG", quality=90)
    (out / "cases.json").write_text(json.dumps(cases, indent=1) + "\n")
    print(f"{len(cases)} JPEG cases in {out}", file=sys.stderr)
    return cases


def main() -> None:
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    write_cases(Path(sys.argv[1]))


if __name__ == "__main__":
    main()
