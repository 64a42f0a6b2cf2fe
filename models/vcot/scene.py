#!/usr/bin/env python3
"""Synthetic camera-like tabletop scenes (PNG) for the dry-run demo and the fixtures.

`--demo` writes the committed dry-run frame firmware_config/recorded/frame_000.png: a 640x480
tabletop with a red cup-like object (plus a few distractors), drawn with PIL primitives so it is
small, deterministic and needs no assets. It is a stand-in for a V4L2 frame, not a photo.
"""

from __future__ import annotations

import argparse
import random
from pathlib import Path

from PIL import Image, ImageDraw, ImageFilter

REPO = Path(__file__).resolve().parents[2]
DEMO_FRAME = REPO / "firmware_config" / "recorded" / "frame_000.png"


def _table(draw: ImageDraw.ImageDraw, w: int, h: int, rng: random.Random) -> None:
    """Wall above, wooden table below, with a few grain lines."""
    horizon = int(h * 0.22)
    draw.rectangle((0, 0, w, horizon), fill=(196, 204, 212))
    base = (156, 112, 72)
    draw.rectangle((0, horizon, w, h), fill=base)
    for _ in range(18):
        y = rng.randint(horizon + 4, h - 1)
        shade = tuple(max(0, c - rng.randint(8, 24)) for c in base)
        draw.line((0, y, w, y + rng.randint(-6, 6)), fill=shade, width=rng.randint(1, 3))


def draw_cup(draw: ImageDraw.ImageDraw, cx: int, cy: int, s: int, color=(200, 30, 35)) -> tuple[int, int, int, int]:
    """A red cup seen from the front-top: body, rim ellipse, handle. Returns its bounding box."""
    w, h = s, int(s * 1.15)
    x0, y0 = cx - w // 2, cy - h // 2
    dark = tuple(int(c * 0.6) for c in color)
    draw.ellipse((x0 + w - 8, y0 + h // 5, x0 + w + w // 3, y0 + h * 3 // 5), outline=dark, width=max(3, s // 10))
    draw.rectangle((x0, y0 + h // 10, x0 + w, y0 + h), fill=color)
    draw.ellipse((x0, y0 + h - h // 8, x0 + w, y0 + h + h // 8), fill=color)
    draw.ellipse((x0, y0, x0 + w, y0 + h // 5), fill=dark, outline=color, width=2)
    draw.line((x0 + w // 5, y0 + h // 4, x0 + w // 5, y0 + h * 9 // 10), fill=(235, 120, 120), width=max(2, s // 14))
    return x0, y0, x0 + w + w // 3, y0 + h + h // 8


def tabletop_scene(seed: int = 0, size: tuple[int, int] = (640, 480), cup_at: tuple[float, float] = (0.36, 0.55)) -> Image.Image:
    """640x480 (default) RGB tabletop with a red cup, a blue box and a green ball."""
    rng = random.Random(seed)
    w, h = size
    img = Image.new("RGB", size)
    d = ImageDraw.Draw(img)
    _table(d, w, h, rng)
    s = min(w, h)
    # distractors first so the cup is on top
    bx, by = int(w * 0.62), int(h * 0.62)
    d.polygon([(bx, by), (bx + s // 6, by - s // 40), (bx + s // 5, by + s // 7), (bx + s // 30, by + s // 6)], fill=(40, 70, 190))
    gx, gy, gr = int(w * 0.18), int(h * 0.78), s // 16
    d.ellipse((gx - gr, gy - gr, gx + gr, gy + gr), fill=(40, 160, 60))
    draw_cup(d, int(w * cup_at[0]), int(h * cup_at[1]), s // 6)
    return img.filter(ImageFilter.GaussianBlur(0.6))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, help="PNG to write (default with --demo: the dry-run frame)")
    ap.add_argument("--demo", action="store_true", help=f"write {DEMO_FRAME.relative_to(REPO)}")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    args = ap.parse_args()
    out = args.out or (DEMO_FRAME if args.demo else None)
    if out is None:
        ap.error("give --out FILE or --demo")
    out.parent.mkdir(parents=True, exist_ok=True)
    tabletop_scene(args.seed, (args.width, args.height)).save(out, optimize=True)
    print(out)


if __name__ == "__main__":
    main()
