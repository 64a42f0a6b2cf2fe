"""Tests of models/vcot/kind_check.py: the crop graspd reproduces, the trainer, the export.

Run: .venv/bin/python -m pytest models/tests/test_kind_check.py -q
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw

from vcot import kind_check as kc

torch.set_num_threads(1)


def test_the_crop_window_is_graspds():
    # src/model/kind_check.rs `the_crop_window_is_the_trainers` asserts the same integers.
    assert kc.crop_window((336, 244, 400, 304)) == (326, 232, 85)
    assert kc.crop_window((0, 0, 3, 3)) == (-2, -2, 8)
    assert kc.crop_window((380, 380, 415, 415)) == (375, 375, 47)


def test_a_crop_off_the_image_is_black_there():
    img = np.full((416, 416, 3), (200, 10, 10), dtype=np.uint8)
    c = kc.square_crop(img, (380, 380, 415, 415))
    assert c.shape == (3, 47, 47)
    assert c[:, 0, 0].tolist() == [200, 10, 10]
    assert c[:, 46, 46].tolist() == [0, 0, 0]


def _dataset(root: Path, n: int, pillars: bool = False) -> Path:
    """Working images with a red disc ("ball") and a blue rectangle ("box") each, and with
    `pillars` a grey square listed as a distractor in scenes.jsonl."""
    (root / "images").mkdir(parents=True)
    lines, scenes = [], []
    for i in range(n):
        img = Image.new("RGB", (416, 416), (150, 140, 130))
        d = ImageDraw.Draw(img)
        bx, by = 40 + 11 * i, 60 + 7 * i
        d.ellipse((bx, by, bx + 50, by + 50), fill=(200, 30, 30))
        rx, ry = 250 - 5 * i, 250
        d.rectangle((rx, ry, rx + 70, ry + 35), fill=(30, 40, 200))
        if pillars:
            d.rectangle((300, 40, 340, 80), fill=(60, 60, 64))
            scenes.append({"scene": f"{i:03d}", "clutter": [{"index": 2, "kind": "pillar", "colour": "grey", "box": [300, 40, 340, 80]}]})
        img.save(root / "images" / f"{i:03d}.png")
        lines.append({"image": f"images/{i:03d}.png", "kind": "ball", "colour": "red", "box": [bx, by, bx + 50, by + 50]})
        lines.append({"image": f"images/{i:03d}.png", "kind": "box", "colour": "blue", "box": [rx, ry, rx + 70, ry + 35]})
    (root / "labels.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    if pillars:
        (root / "scenes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in scenes))
    return root


def test_extract_train_export_tells_the_kinds_apart(tmp_path):
    data = _dataset(tmp_path / "data", 12)
    cache = tmp_path / "cache.pt"
    kc.extract([data], cache, jitters=3, seed=0, jobs=1)
    c = torch.load(cache)
    assert c["kinds"] == ["ball", "box", "none"] and c["colours"] == ["blue", "red"]
    assert (c["yc"] == -100).sum() == (c["y"] == 2).sum(), "the bare table has no colour"
    assert c["x"].shape[1:] == (3, kc.INPUT, kc.INPUT) and c["x"].dtype == torch.uint8
    # 12 images x 2 labels x 3 crops, and a bare-table crop per image where one fits.
    assert (c["y"] < 2).sum() == 72 and (c["y"] == 2).sum() > 0
    meta = kc.train(cache, tmp_path / "w", epochs=6, batch=16, lr=3e-3, seed=0, width=8)
    assert meta["kinds"] == ["ball", "box", "none"]
    kc.export(tmp_path / "w", tmp_path / "pkg")
    manifest = json.loads((tmp_path / "pkg" / "manifest.json").read_text())
    assert manifest["format"] == kc.FORMAT and manifest["kinds"] == ["ball", "box", "none"]
    assert manifest["colours"] == ["blue", "red"] and all(len(v["probabilities"]) == 5 for v in manifest["verify"])
    module = torch.jit.load(str(tmp_path / "pkg" / "kind_check.pt"))
    img = np.asarray(Image.open(data / "images" / "005.png").convert("RGB"))
    with torch.no_grad():
        ball = module(kc.square_crop(img, (95, 95, 145, 145)))
        box = module(kc.square_crop(img, (225, 250, 295, 285)))
    # Two distributions: over the kinds, then over the colours.
    assert abs(float(ball[:3].sum()) - 1.0) < 1e-5 and abs(float(ball[3:].sum()) - 1.0) < 1e-5
    assert int(ball[:3].argmax()) == 0 and int(box[:3].argmax()) == 1, (ball, box)
    assert int(ball[3:].argmax()) == 1 and int(box[3:].argmax()) == 0, (ball, box)


def test_extract_takes_the_listed_distractors_as_none(tmp_path):
    data = _dataset(tmp_path / "data", 4, pillars=True)
    cache = tmp_path / "cache.pt"
    kc.extract([data], cache, jitters=3, seed=0, jobs=1)
    c = torch.load(cache)
    assert c["kinds"] == ["ball", "box", "none"]
    # 4 images x 2 labels x 3 crops; per image a pillar box and 2 jittered ones, and a bare-table box where one fits.
    none = int((c["y"] == 2).sum())
    assert (c["y"] < 2).sum() == 24 and 12 <= none <= 16, none
    assert (c["yc"] == -100).sum() == none, "a distractor is not learnt as a colour"
    # The pillar's own box is among them, uncropped but for the resize.
    img = np.asarray(Image.open(data / "images" / "000.png").convert("RGB"))
    want = torch.from_numpy(kc._stored(img, (300, 40, 340, 80)))
    assert any(torch.equal(want, x) for x, y in zip(c["x"], c["y"]) if y == 2)


def test_export_refuses_a_folder_of_another_format(tmp_path):
    kc.random_weights(tmp_path / "w", ["ball", "none"])
    cfg = json.loads((tmp_path / "w" / "config.json").read_text())
    cfg["format"] = "something-else"
    (tmp_path / "w" / "config.json").write_text(json.dumps(cfg))
    try:
        kc.export(tmp_path / "w", tmp_path / "pkg")
    except SystemExit as e:
        assert "format" in str(e)
    else:
        raise AssertionError("export accepted another format")


def test_sweep_drops_the_commands_a_threshold_refuses(tmp_path):
    look = lambda p, c=None: {"named": "ball", "p_named": p, "seen": "cup", "p_seen": 0.9, "passed": True,  # noqa: E731
                              "colour": None if c is None else {"named": "red", "p_named": c}}
    results = [
        {"trial": 0, "success": True, "wrong_object": False, "kind_check": look(0.9)},
        {"trial": 1, "success": False, "wrong_object": True, "kind_check": look(0.04)},
        {"trial": 2, "success": True, "wrong_object": False, "kind_check": look(0.9, 0.15)},
        {"trial": 3, "success": False, "wrong_object": False, "kind_check": None},
    ]
    (tmp_path / "t.json").write_text(json.dumps({"results": results}))
    rows = kc.sweep(tmp_path / "t.json", [0.0, 0.05, 0.2])
    assert [(r["success"], r["wrong_object"], r["kind_refused"], r["right_refused"]) for r in rows] == [
        (2, 1, 0, 0), (2, 0, 1, 0), (1, 0, 2, 1)]
    assert rows[1]["wrong_refused"] == [1]


def _cell_frames(root: Path, n: int) -> Path:
    """A new cell's recorded frames (640 x 480) with a green "mug" and a yellow "tennis ball",
    labelled in CVAT 1.1 XML as an operator would (a box and a rotated grasp box per object)."""
    root.mkdir(parents=True)
    images = []
    for i in range(n):
        img = Image.new("RGB", (640, 480), (90, 70, 50))
        d = ImageDraw.Draw(img)
        mx, my, tx, ty = 60 + 9 * i, 80 + 5 * i, 300 - 6 * i, 250
        d.rectangle((mx, my, mx + 60, my + 80), fill=(40, 170, 60))
        d.ellipse((tx, ty, tx + 50, ty + 50), fill=(230, 210, 40))
        img.save(root / f"frame_{i:03d}.png")
        images.append(
            f'  <image id="{i}" name="frame_{i:03d}.png" width="640" height="480">\n'
            f'    <box label="green mug" xtl="{mx}" ytl="{my}" xbr="{mx + 61}" ybr="{my + 81}"></box>\n'
            f'    <box label="green mug" xtl="{mx + 10}" ytl="{my + 30}" xbr="{mx + 50}" ybr="{my + 50}" rotation="0"></box>\n'
            f'    <box label="tennis ball" xtl="{tx}" ytl="{ty}" xbr="{tx + 51}" ybr="{ty + 51}"></box>\n'
            f'    <box label="tennis ball" xtl="{tx + 5}" ytl="{ty + 15}" xbr="{tx + 45}" ybr="{ty + 35}" rotation="90"></box>\n'
            "  </image>\n")
    (root / "labels.xml").write_text('<?xml version="1.0"?>\n<annotations>\n  <version>1.1</version>\n'
                                     + "".join(images) + "</annotations>\n")
    return root / "labels.xml"


def test_a_cells_cvat_labels_become_the_kind_checks_kinds_and_colours(tmp_path):
    """Issue 35 item 4: the kind check trains from the cell's own labels: each object name's last
    word is a kind, a colour word before it a colour, so the daemon checks every object the cell
    names ("tennis ball" -> ball, "green mug" -> mug, green), with or without the simulated kinds."""
    assert kc.kind_and_colour("green mug") == ("mug", "green")
    assert kc.kind_and_colour("Tennis Ball") == ("ball", None)
    xml = _cell_frames(tmp_path / "cell", 8)
    cache = tmp_path / "cell.pt"
    kc.extract([], cache, jitters=3, seed=0, jobs=1, labels=[str(xml)], roi="top_left")
    c = torch.load(cache)
    assert c["kinds"] == ["ball", "mug", "none"] and c["colours"] == ["green"]
    # 8 frames x 2 objects x 3 crops, and a bare-table crop per frame where one fits.
    assert (c["y"] < 2).sum() == 48 and (c["y"] == 2).sum() > 0
    assert (c["yc"] == 0).sum() == 24, "the mug's crops carry its colour; the ball's name has none"
    # The crop of a label is the working image's (the frame's top-left 480 square at 416/480).
    frame = Image.open(tmp_path / "cell" / "frame_000.png").convert("RGB").crop((0, 0, 480, 480))
    working = np.asarray(frame.resize((416, 416), Image.Resampling.BICUBIC))
    s = 416 / 480
    box = (round(60 * s), round(80 * s), round(121 * s) - 1, round(161 * s) - 1)
    assert torch.equal(torch.from_numpy(kc._stored(working, box)), c["x"][0])
    # With the simulated dataset too: the cell's kinds beside the simulated ones.
    both = tmp_path / "both.pt"
    kc.extract([_dataset(tmp_path / "sim", 4)], both, jitters=3, seed=0, jobs=1, labels=[str(xml)])
    b = torch.load(both)
    assert b["kinds"] == ["ball", "box", "mug", "none"] and b["colours"] == ["blue", "green", "red"]
    # Trained and exported, the package names the cell's kinds (graspd's named_kind reads them).
    kc.train(cache, tmp_path / "w", epochs=2, batch=16, lr=3e-3, seed=0, width=8)
    kc.export(tmp_path / "w", tmp_path / "pkg")
    manifest = json.loads((tmp_path / "pkg" / "manifest.json").read_text())
    assert manifest["kinds"] == ["ball", "mug", "none"] and manifest["colours"] == ["green"]
