"""Tests of models/train.py and its data readers (tiny presets, CPU, seconds each).

Run: .venv/bin/python -m pytest models/tests/test_train.py -q
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import pytest
import torch
from PIL import Image, ImageDraw
from safetensors.torch import load_file

from vcot import train
from vcot.checkpoint import write_checkpoint
from vcot.common import LOC_COUNT, NUM_ACTION_TOKENS, load_checkpoint
from vcot.reference import ReferenceOptions, crop_region, load_reference, run_query
from vcot.train import grasp_loc_loss
from vcot.train_data import (
    IGNORE, LabelError, SampleSet, Target, build_sample, collate, read_any, read_cvat, read_labels_jsonl,
    patch_objectness, pixels_from_small, write_labels_jsonl,
)
from vcot.reference import siglip_pixels, siglip_resize

torch.set_num_threads(1)


def _scene(path: Path, size: tuple[int, int], rects: list[tuple[int, int, int, int, tuple]]) -> None:
    img = Image.new("RGB", size, (120, 110, 100))
    d = ImageDraw.Draw(img)
    for x1, y1, x2, y2, colour in rects:
        d.rectangle((x1, y1, x2, y2), fill=colour)
    img.save(path)


@pytest.fixture(scope="module")
def jsonl_data(tmp_path_factory) -> Path:
    """A labels.jsonl folder (graspd's dataset layout): 12 working images, one or two objects each."""
    root = tmp_path_factory.mktemp("jsonl")
    (root / "images").mkdir()
    lines = []
    for i in range(12):
        x, y = 40 + 25 * i, 60 + 20 * (i % 7)
        rects = [(x, y, x + 60, y + 40, (200, 30, 30)), (300 - 20 * (i % 5), 300, 340 - 20 * (i % 5), 380, (30, 40, 200))]
        _scene(root / "images" / f"{i:03d}.png", (416, 416), rects)
        lines.append({"id": f"{i:03d}_0", "image": f"images/{i:03d}.png", "object": "red box", "kind": "box",
                      "colour": "red", "split": "seen", "box": [x, y, x + 60, y + 40],
                      "grasps": [[x + 30, y + 20, 56, 14, 90.0], [x + 15, y + 20, 56, 14, 90.0]], "frame_size": [640, 480]})
        a = 300 - 20 * (i % 5)
        lines.append({"id": f"{i:03d}_1", "image": f"images/{i:03d}.png", "object": "blue box", "box": [a, 300, a + 40, 380],
                      "grasps": [[a + 20, 340, 56, 14, 0.0]]})
    (root / "labels.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    return root


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ck") / "tiny"
    write_checkpoint(out, "tiny", "mlp", 0, demo=False, layout="graspd")
    return out


def run_train(*args: str) -> Path:
    train.main(["--no-progress", "--threads", "1", *args])
    return Path(args[list(args).index("--out") + 1])


def log_of(ck: Path) -> list[dict]:
    return [json.loads(x) for x in (ck / "train_log.jsonl").read_text().splitlines()]


# --- readers -----------------------------------------------------------------------------------
def test_labels_jsonl_reader_and_its_errors(jsonl_data, tmp_path):
    t = read_labels_jsonl(jsonl_data)
    assert len(t) == 24 and t[0].object == "red box" and t[0].grasps[0] == (70.0, 80.0, 56.0, 14.0, 90.0)
    bad = tmp_path / "labels.jsonl"
    bad.write_text('{"image": "a.png", "object": "cup", "box": [10, 10, 5, 20], "grasps": [[1,2,3,4,5]]}\n')
    with pytest.raises(LabelError, match=r"labels.jsonl:1: field 'box'"):
        read_labels_jsonl(tmp_path)
    bad.write_text('\n{"image": "a.png", "object": "cup", "box": [1, 1, 5, 20]}\n')
    with pytest.raises(LabelError, match=r"labels.jsonl:2: missing field 'grasps'"):
        read_labels_jsonl(tmp_path)


CVAT = """<?xml version="1.0" encoding="utf-8"?>
<annotations>
  <version>1.1</version>
  <image id="0" name="0000.png" width="640" height="480">
    <box label="cup" occluded="0" xtl="48.0" ytl="96.0" xbr="144.0" ybr="192.0"/>
    <polygon label="cup" points="60,100;120,100;120,180" grasp_label="96 144 72 24 350"/>
    <box label="banana" xtl="240.0" ytl="240.0" xbr="336.0" ybr="288.0"/>
    <box label="banana" xtl="258.0" ytl="252.0" xbr="318.0" ybr="276.0" rotation="30.0"/>
    <box label="grasp" xtl="276.0" ytl="252.0" xbr="300.0" ybr="276.0">
      <attribute name="object">banana</attribute>
    </box>
  </image>
  <image id="1" name="0001.png" width="480" height="480">
    <box label="cup" xtl="0" ytl="0" xbr="240" ybr="480"/>
    <box label="cup" xtl="60" ytl="60" xbr="180" ybr="120" rotation="90"/>
  </image>
</annotations>
"""


def test_written_labels_read_back_whole(jsonl_data, tmp_path):
    """write_labels_jsonl (CVAT frames -> graspd eval's layout) keeps every field, grasps included."""
    targets = read_labels_jsonl(jsonl_data)
    assert write_labels_jsonl(targets, tmp_path / "out") == len(targets)
    back = read_labels_jsonl(tmp_path / "out")
    assert [(t.object, t.grasps) for t in back] == [(t.object, t.grasps) for t in targets]
    assert [t.box for t in back] == [tuple(float(int(v)) for v in t.box) for t in targets]


def test_batches_by_kind_cover_the_epoch_once_each_of_one_kind():
    kinds = ["grasp", "detect", "grasp", "grasp", "detect", "grasp", "grasp"]
    got = train.batches_by_kind(kinds, 2, seed=3, epoch=0)
    assert sorted(i for b in got for i in b) == list(range(len(kinds)))
    assert all(len({kinds[i] for i in b}) == 1 and len(b) <= 2 for b in got)
    assert got == train.batches_by_kind(kinds, 2, seed=3, epoch=0)
    assert got != train.batches_by_kind(kinds, 2, seed=3, epoch=1)


def test_the_image_cache_gives_siglip_pixels_bit_for_bit(jsonl_data, tiny_ckpt):
    """The cache keeps bytes (W and its 224-px resize), not floats: what a sample sees from a cache
    hit must be exactly what siglip_pixels gives, or --image-cache would change the result."""
    import numpy as np
    rng = np.random.default_rng(7)
    for img in [Image.fromarray(rng.integers(0, 256, (416, 416, 3), dtype=np.uint8)),
                Image.open(sorted(jsonl_data.glob("images/*.png"))[0])]:
        assert torch.equal(pixels_from_small(siglip_resize(img)), siglip_pixels(img))
    m = load_checkpoint(tiny_ckpt)
    targets = read_labels_jsonl(jsonl_data)
    cached = SampleSet.make(targets, m.tokenizer, m.ids, "mlp", bbox_ratio=1.0, seed=0)
    uncached = SampleSet.make(targets, m.tokenizer, m.ids, "mlp", bbox_ratio=1.0, seed=0)
    uncached.cache_limit = 0
    for k in [0, 1, 0, 1]:  # the second pass of 0 and 1 comes from the cache
        a, b = cached.get(k), uncached.get(k)
        assert a.ids == b.ids and all(torch.equal(x, y) for x, y in zip(a.images, b.images))
    assert len(cached.cache) > 0 and len(uncached.cache) == 0


def test_patch_objectness_marks_the_patches_under_the_box():
    # W is 416 px over 16 patches of 26 px: centres at 13, 39, 65, ...
    m = patch_objectness((0, 0, 51, 25))  # centres x 13, 39 (<= 52) and y 13 (<= 26)
    assert len(m) == 256 and sum(m) == 2 and m[0] == m[1] == 1.0
    tiny = patch_objectness((100, 200, 105, 204))  # between centres: the patch under its centre
    assert sum(tiny) == 1 and tiny[(202 // 26) * 16 + 102 // 26] == 1.0


def test_patch_objectness_follows_the_models_patch_grid():
    # 8 x 8 patches of 52 px (28-px patches on 224): centres at 26, 78, ...
    m = patch_objectness((0, 0, 80, 30), 64)
    assert len(m) == 64 and sum(m) == 2 and m[0] == m[1] == 1.0


def test_larger_patches_train_export_and_match_the_reference(jsonl_data, tmp_path, monkeypatch):
    """A preset with 28-px patches (train.py's sees-fast) has 64 image tokens per image: training,
    the exported manifest and the runtime's prompts all follow the checkpoint, and the package
    still equals the HF reference token for token (export's own --verify)."""
    from vcot.checkpoint import PRESETS
    from vcot.export import compare, export
    from vcot.reference import HFRunner
    from vcot.runner import TorchScriptRunner

    monkeypatch.setitem(train.LEARN_PRESETS, "tiny-p28", dataclasses.replace(PRESETS["tiny"], patch_size=28))
    ck = run_train("--init", "preset:tiny-p28", "--head", "lm", "--data", str(jsonl_data), "--out", str(tmp_path / "ck"),
                   "--train", "all", "--steps", "2", "--batch", "4", "--eval-every", "100", "--aux-objectness", "1.0")
    m = load_checkpoint(ck)
    assert m.image_tokens == 64 and m.vision.embeddings.position_embedding.weight.shape[0] == 64
    manifest = export(ck, tmp_path / "pkg", head="lm")
    assert manifest["image_tokens"] == 64
    scene = read_labels_jsonl(jsonl_data)[0].image
    ref, got = run_query(HFRunner(m, "prefix_bidirectional"), scene, "red box"), run_query(TorchScriptRunner(tmp_path / "pkg"), scene, "red box")
    assert ref.turn1_prompt_ids.count(m.ids.image) == 64 and (ref.turn2_prompt_ids is None or ref.turn2_prompt_ids.count(m.ids.image) == 128)
    rep = compare(ref, got)
    assert all(v for k, v in rep.items() if k.endswith("_equal")), rep


def test_aux_objectness_trains_and_is_not_saved(jsonl_data, tmp_path):
    ck = run_train("--init", "preset:tiny", "--data", str(jsonl_data), "--out", str(tmp_path / "ck"), "--train", "all",
                   "--steps", "3", "--batch", "4", "--lr", "1e-3", "--eval-every", "100", "--log-every", "1",
                   "--aux-objectness", "1.0", "--batch-by-kind", "--bbox-ratio", "2")
    log = log_of(ck)
    assert all("obj" in r for r in log)
    keys = set(load_file(str(ck / "model.safetensors")))
    plain = run_train("--init", "preset:tiny", "--data", str(jsonl_data), "--out", str(tmp_path / "plain"),
                      "--train", "all", "--steps", "1", "--batch", "4", "--eval-every", "100")
    assert keys == set(load_file(str(plain / "model.safetensors")))


def test_aux_grasp_loc_reads_the_grasp_through_the_loc_rows(jsonl_data, tiny_ckpt):
    m = load_checkpoint(tiny_ckpt, torch.float32, "mlp", None, attention="sdpa")
    rows = m.lm.lm_head.weight[m.ids.loc0:m.ids.loc0 + LOC_COUNT]
    tgt = torch.tensor([[0.25, 0.5, 0.1, 0.9, 3.0]])
    want = (tgt[0, :4] * (LOC_COUNT - 1)).long()
    hid = torch.zeros(NUM_ACTION_TOKENS, rows.shape[1])
    hid[:4] = rows[want].detach() * 50  # hidden states that point at the right <loc> rows
    right = float(grasp_loc_loss(m, hid, tgt, 0.0))
    hid[:4] = rows[(want + 300) % LOC_COUNT].detach() * 50
    assert right < float(grasp_loc_loss(m, hid, tgt, 0.0))


def test_aux_grasp_loc_and_angle_weight_train_and_are_logged(jsonl_data, tmp_path):
    ck = run_train("--init", "preset:tiny", "--data", str(jsonl_data), "--out", str(tmp_path / "ck"), "--train", "all",
                   "--steps", "4", "--batch", "4", "--lr", "1e-3", "--eval-every", "100", "--log-every", "1",
                   "--aux-grasp-loc", "1.0", "--angle-weight", "1.0", "--loc-sigma", "4", "--batch-by-kind")
    log = log_of(ck)
    assert any("gloc" in r for r in log) and all(r["gloc"] > 0 for r in log if "gloc" in r)
    cfg = json.loads((ck / "config.json").read_text())
    meta = json.dumps(cfg)
    assert '"aux_grasp_loc": 1.0' in meta and '"angle_weight": 1.0' in meta


def test_cvat_reader_maps_frames_like_inference(tmp_path):
    (tmp_path / "cvat.xml").write_text(CVAT)
    t = {(x.image.name, x.object): x for x in read_cvat(tmp_path / "cvat.xml")}
    s = 416 / 480  # 640x480 frame: top-left 480 square -> 416
    cup = t[("0000.png", "cup")]
    assert cup.roi == (0, 0, 480)
    assert cup.box == pytest.approx((48 * s, 96 * s, 144 * s, 192 * s))
    assert cup.grasps == [pytest.approx((96 * s, 144 * s, 72 * s, 24 * s, 170.0))]  # 350 deg = 170 mod 180
    ban = t[("0000.png", "banana")]
    assert ban.grasps[0] == pytest.approx((288 * s, 264 * s, 60 * s, 24 * s, 30.0))  # CVAT 1.1 rotated box
    assert ban.grasps[1] == pytest.approx((288 * s, 264 * s, 24 * s, 24 * s, 0.0))  # `grasp` label + object attr
    square = t[("0001.png", "cup")]  # a 480x480 image: the same scale, no offset
    assert square.grasps[0] == pytest.approx((120 * s, 90 * s, 120 * s, 60 * s, 90.0))
    # an explicit ROI (working.rs's x,y,side) shifts and scales the same way
    one = CVAT[:CVAT.index('  <image id="1"')] + "</annotations>\n"
    (tmp_path / "one.xml").write_text(one)
    e = {(x.image.name, x.object): x for x in read_cvat(tmp_path / "one.xml", roi="40,0,400")}
    assert e[("0000.png", "cup")].box == pytest.approx(((48 - 40) * 416 / 400, 96 * 416 / 400, 104 * 416 / 400, 192 * 416 / 400))


def test_cvat_reader_refuses_boxes_outside_the_roi_and_bad_grasps(tmp_path):
    (tmp_path / "a.xml").write_text(CVAT)
    with pytest.raises(LabelError, match="leaves the working ROI x=80"):
        read_cvat(tmp_path / "a.xml", roi="centred")  # the cup at x=48 is left of the centred square
    (tmp_path / "b.xml").write_text(CVAT.replace("96 144 72 24 350", "96 144 72"))
    with pytest.raises(LabelError, match=r"b.xml: image 0 <polygon label='cup'>: grasp_label must be"):
        read_cvat(tmp_path / "b.xml")


def test_working_image_of_a_cvat_frame_is_the_roi_resized(tmp_path):
    _scene(tmp_path / "0000.png", (640, 480), [(48, 96, 144, 192, (250, 0, 0)), (500, 0, 639, 479, (0, 250, 0))])
    (tmp_path / "cvat.xml").write_text(CVAT)
    cup = next(x for x in read_cvat(tmp_path / "cvat.xml") if x.object == "cup" and x.image.name == "0000.png")
    W = cup.working()
    assert W.size == (416, 416)
    assert W.getpixel((int(96 * 416 / 480), int(144 * 416 / 480))) == (250, 0, 0)  # the cup is where its label says
    assert W.getpixel((415, 10))[1] < 200  # the green bar at x >= 500 is outside the top-left square


# --- samples and batches -----------------------------------------------------------------------
def test_samples_follow_the_official_layout(jsonl_data, tiny_ckpt):
    m = load_checkpoint(tiny_ckpt)
    t = read_labels_jsonl(jsonl_data)[0]  # box (40, 60, 100, 100)
    d = build_sample(t, "detect", m.tokenizer, m.ids, "mlp")
    assert d.ids[-5:] == [m.ids.loc0 + int(v / 416 * 1023) for v in (60, 40, 100, 100)] + [m.ids.eos]
    assert d.labels[:d.prefix_len] == [IGNORE] * d.prefix_len and d.labels[d.prefix_len:] == d.ids[d.prefix_len:]
    assert d.ids[d.prefix_len - 1] == m.ids.newline and len(d.images) == 1
    g = build_sample(t, "grasp", m.tokenizer, m.ids, "mlp")
    assert g.ids.count(m.ids.action) == 22 and g.ids.count(m.ids.image) == 512
    assert g.labels[-1] == m.ids.eos and sum(x != IGNORE for x in g.labels) == 1  # token loss on <eos> alone
    assert g.action == pytest.approx([70 / 416, 80 / 416, 56 / 416, 14 / 416, 9.0])  # row 0, bin floor(90/10)
    from vcot.reference import siglip_pixels
    W = t.working()
    assert torch.equal(g.images[1], siglip_pixels(W.crop(crop_region((40, 60, 100, 100)))))  # GT-box crop, §3
    lm = build_sample(t, "grasp", m.tokenizer, m.ids, "lm")
    assert lm.ids[-6:-1] == [m.ids.loc0 + int(v * 1023) for v in (70 / 416, 80 / 416, 56 / 416, 14 / 416, 0.5)]


def test_absent_samples_name_what_is_not_in_the_image_and_answer_eos(jsonl_data, tiny_ckpt, tmp_path):
    m = load_checkpoint(tiny_ckpt)
    # Every image holds a red box and a blue cup: the names absent from all of them are these two.
    ts = [dataclasses.replace(t, kind="box", colour="red") if t.object == "red box"
          else dataclasses.replace(t, object="blue cup", kind="cup", colour="blue") for t in read_labels_jsonl(jsonl_data)]
    s = SampleSet.make(ts, m.tokenizer, m.ids, "mlp", 1.0, 0, absent_ratio=1.0)
    assert len(s.absent) == len(ts) and set(s.absent.values()) == {"blue box", "red cup"}
    k = next(iter(s.absent))
    a = s.get(k)
    assert a.kind == "absent" and len(a.images) == 1 and a.objectness == [0.0] * 256
    assert a.labels[a.prefix_len:] == [m.ids.eos] and a.ids[-1] == m.ids.eos
    assert f"detect {s.absent[k]}" in m.tokenizer.decode(a.ids[:a.prefix_len])
    assert len(SampleSet.make(ts, m.tokenizer, m.ids, "mlp", 1.0, 0).absent) == 0  # off by default
    # Labels without kinds and colours give no absent names: training says so instead of ignoring the flag.
    with pytest.raises(SystemExit, match="kind and colour"):
        run_train("--init", "preset:tiny", "--data", str(jsonl_data), "--out", str(tmp_path / "ck"),
                  "--steps", "1", "--batch", "4", "--absent-ratio", "0.5")


def test_lookalike_absent_names_are_absent_kinds_that_look_like_the_object(jsonl_data, tiny_ckpt):
    m = load_checkpoint(tiny_ckpt)
    ts = [dataclasses.replace(t, kind="box", colour="red") if t.object == "red box"
          else dataclasses.replace(t, object="blue cup", kind="cup", colour="blue") for t in read_labels_jsonl(jsonl_data)]
    # Only kinds the labels know are named; add a ball elsewhere so that "ball" is one of them.
    ball = dataclasses.replace(ts[0], image=Path("elsewhere.png"), object="green ball", kind="ball", colour="green")
    s = SampleSet.make(ts + [ball], m.tokenizer, m.ids, "mlp", 1.0, 0, absent_ratio=1.0, absent_names="lookalike")
    names = {ts[i].kind: set() for i in range(len(ts))}
    for k, name in s.absent.items():
        i, kind = s.items[k]
        assert kind == "absent"
        if i < len(ts):
            names[ts[i].kind].add(name)
    # The cup's lookalike among the known kinds is the ball (bare or blue); the box has none here
    # (its lookalike, a can, is a kind no label has), nor has the lone ball (cups and boxes are
    # present only in other images, so in its own a cup is absent: "cup" or "green cup").
    assert names["cup"] == {"ball", "blue ball"} and names["box"] == set()
    assert {n for k, n in s.absent.items() if s.items[k][0] == len(ts)} <= {"cup", "green cup"}


def test_collate_builds_the_prefix_lm_mask(jsonl_data, tiny_ckpt):
    m = load_checkpoint(tiny_ckpt)
    t = read_labels_jsonl(jsonl_data)[0]
    d, g = build_sample(t, "detect", m.tokenizer, m.ids, "mlp"), build_sample(t, "grasp", m.tokenizer, m.ids, "mlp")
    b = collate([d, g], m.ids.pad)
    vis = b["bias"][:, 0] == 0
    n, p = len(d.ids), d.prefix_len
    assert vis[0, 0, p - 1] and vis[0, 0, 10]  # prefix: both ways
    assert not vis[0, p, p + 1] and vis[0, p + 1, p]  # suffix: causal
    assert not vis[0, 3, n] and vis[0, n + 5, n - 1] and not vis[0, n + 5, n]  # padding keys never visible
    assert vis[1][:, :-1].all() and vis[1][-1].all()  # the grasp prompt (actions incl.) both ways; <eos> sees all
    assert not vis[1][0, -1]  # ... but no prompt token sees the suffix
    assert b["pixels"].shape[0] == 3 and b["actions"].shape == (1, 5)
    assert b["positions"][0, 0] == 1  # 1-based positions


# --- training ----------------------------------------------------------------------------------
def test_short_run_loss_falls_and_writes_the_released_layout(jsonl_data, tmp_path):
    ck = run_train("--init", "preset:tiny", "--data", str(jsonl_data), "--out", str(tmp_path / "ck"), "--train", "all",
                   "--steps", "40", "--batch", "4", "--lr", "3e-3", "--eval-every", "20", "--log-every", "1",
                   "--val-fraction", "0.2", "--seed", "3")
    log = log_of(ck)
    first = sum(r["loss"] for r in log[:5]) / 5
    last = sum(r["loss"] for r in log[-5:]) / 5
    assert last < 0.6 * first, (first, last)
    vals = [r["val_loss"] for r in log if "val_loss" in r]
    assert len(vals) == 2 and vals[1] < vals[0]
    cfg = json.loads((ck / "config.json").read_text())
    assert cfg["graspd_training"]["mask"] == "prefix_bidirectional" and "graspd_random_checkpoint" not in cfg
    assert cfg["graspd_training"]["trained_parts"] == list(train.PARTS)
    ref = load_reference(ck, ReferenceOptions())  # loads in the layout reference.py/export.py read
    res = run_query(ref, read_labels_jsonl(jsonl_data)[0].image, "red box")
    assert res.detect_token_ids  # it ran; whether the box is valid after 40 steps is not the point


def test_the_default_models_recipe_learns_in_a_shortened_run(jsonl_data, tmp_path):
    """models/trained/sees-fast/README.md's command (preset, head, losses, batching), shortened:
    the held-out loss falls. The full run is four phases, 29500 steps on 30000 scenes (docs/trained-model.md)."""
    ck = run_train("--init", "preset:sees-fast", "--head", "lm", "--data", str(jsonl_data), "--out", str(tmp_path / "ck"),
                   "--train", "all", "--steps", "30", "--batch", "8", "--lr", "1.5e-3", "--warmup-steps", "5",
                   "--batch-by-kind", "--bbox-ratio", "1", "--grasp-target", "central", "--loc-sigma", "8",
                   "--aux-objectness", "1.0", "--eval-every", "15", "--log-every", "1", "--val-fraction", "0.2",
                   "--seed", "1")
    log = log_of(ck)
    vals = [r["val_tok"] for r in log if "val_tok" in r]
    assert len(vals) == 2 and vals[1] < vals[0], vals
    assert sum(r["loss"] for r in log[-5:]) < 0.8 * sum(r["loss"] for r in log[:5])
    assert load_checkpoint(ck).image_tokens == 64


def test_training_is_deterministic_and_resumes_bit_for_bit(jsonl_data, tmp_path):
    common = ["--init", "preset:tiny", "--data", str(jsonl_data), "--train", "all", "--batch", "3", "--lr", "1e-3",
              "--steps", "4", "--eval-every", "100", "--seed", "5"]
    a = run_train(*common, "--out", str(tmp_path / "a"), "--save-every", "2")
    b = run_train(*common, "--out", str(tmp_path / "b"))
    c = run_train(*common, "--out", str(tmp_path / "c"), "--resume", str(tmp_path / "a" / "checkpoint-2"))
    wa, wb, wc = (load_file(str(x / "model.safetensors")) for x in (a, b, c))
    assert all(torch.equal(wa[k], wb[k]) for k in wa), "same seed, different weights"
    assert all(torch.equal(wa[k], wc[k]) for k in wa), "a resumed run differs from the uninterrupted one"
    w0 = load_file(str(a / "checkpoint-2" / "model.safetensors"))
    assert any(not torch.equal(w0[k], wa[k]) for k in wa)
    d = run_train(*[x if x != "5" else "6" for x in common], "--out", str(tmp_path / "d"))
    wd = load_file(str(d / "model.safetensors"))
    assert any(not torch.equal(wa[k], wd[k]) for k in wa), "the seed changes nothing"


def test_finetune_from_cvat_labels_keeps_siglip_frozen(tiny_ckpt, tmp_path):
    """The cell's path: recorded frames + CVAT XML -> train.py (official parts: SigLIP frozen)."""
    frames = tmp_path / "frames"
    frames.mkdir()
    _scene(frames / "0000.png", (640, 480), [(48, 96, 144, 192, (220, 30, 30)), (240, 240, 336, 288, (230, 200, 40))])
    _scene(frames / "0001.png", (480, 480), [(0, 0, 240, 480, (220, 30, 30))])
    (tmp_path / "cvat.xml").write_text(CVAT)
    ck = run_train("--init", str(tiny_ckpt), "--data", str(tmp_path / "cvat.xml"), "--images", str(frames),
                   "--out", str(tmp_path / "ft"), "--steps", "12", "--batch", "2", "--lr", "1e-3",
                   "--val-fraction", "0", "--log-every", "1")
    before, after = load_file(str(tiny_ckpt / "model.safetensors")), load_file(str(ck / "model.safetensors"))
    vis = [k for k in before if k.startswith("image_encoder.")]
    assert vis and all(torch.equal(before[k], after[k]) for k in vis)
    for prefix in ("image_projector.", "language_model.model.layers.", "language_model.model.embed_tokens",
                   "action_head."):
        assert any(not torch.equal(before[k], after[k]) for k in before if k.startswith(prefix)), prefix
    log = log_of(ck)
    assert log[-1]["loss"] < log[0]["loss"]
    assert json.loads((ck / "config.json").read_text())["graspd_training"]["trained_parts"] == list(train.OFFICIAL_PARTS)


def test_lm_head_variant_trains_and_evaluates(jsonl_data, tmp_path):
    # the LM head variant has no action head: the held-out pass used to call None.eval()
    ck = run_train("--init", "preset:tiny", "--head", "lm", "--data", str(jsonl_data), "--out", str(tmp_path / "lm"),
                   "--train", "all", "--steps", "2", "--batch", "4", "--eval-every", "1", "--log-every", "1")
    assert all("val_tok" in r for r in log_of(ck))


def test_3b_options_lora_checkpointing_bf16_on_the_tiny_preset(jsonl_data, tiny_ckpt, tmp_path):
    """The options the 3B uses on one GPU (LoRA, gradient checkpointing, bf16 autocast), here on CPU."""
    ck = run_train("--init", str(tiny_ckpt), "--data", str(jsonl_data), "--out", str(tmp_path / "lora"),
                   "--lora", "4", "--grad-checkpointing", "--bf16", "--steps", "3", "--batch", "2", "--lr", "1e-2",
                   "--val-fraction", "0", "--save-every", "2")
    before, after = load_file(str(tiny_ckpt / "model.safetensors")), load_file(str(ck / "model.safetensors"))
    assert set(after) == set(before)  # adapters merged: the released key names only
    q = "language_model.model.layers.0.self_attn.q_proj.weight"
    assert not torch.equal(before[q], after[q])
    assert not torch.equal(before["language_model.model.embed_tokens.weight"], after["language_model.model.embed_tokens.weight"])
    vis = [k for k in before if k.startswith("image_encoder.")]
    assert all(torch.equal(before[k], after[k]) for k in vis)
    st = torch.load(ck / "checkpoint-2" / "trainer_state.pt", weights_only=False)
    assert any("lora_" in k for k in st["trainable"]) and not any(k.startswith("vision.") for k in st["trainable"])
    # resuming a LoRA run restarts from the init checkpoint + the saved adapters, to the same weights
    again = run_train("--init", str(tiny_ckpt), "--data", str(jsonl_data), "--out", str(tmp_path / "lora2"),
                      "--lora", "4", "--grad-checkpointing", "--bf16", "--steps", "3", "--batch", "2", "--lr", "1e-2",
                      "--val-fraction", "0", "--resume", str(ck / "checkpoint-2"))
    w2 = load_file(str(again / "model.safetensors"))
    assert all(torch.equal(after[k], w2[k]) for k in after)


def test_bad_options_are_refused(jsonl_data, tmp_path):
    with pytest.raises(SystemExit, match="unknown part"):
        run_train("--init", "preset:tiny", "--data", str(jsonl_data), "--out", str(tmp_path / "x"), "--train", "eyes")
    with pytest.raises(LabelError, match="neither labels.jsonl"):
        read_any(str(tmp_path))


# --- the grounding study (models/grounding_study.py) ------------------------------------------------
def test_grounding_classes_and_thresholds():
    from vcot.grounding import classify, thresholds
    named, other = [0, 0, 100, 100], [200, 200, 300, 300]
    assert classify([0, 0, 100, 90], named, [other]) == "right"
    assert classify([200, 205, 300, 300], named, [other]) == "wrong"
    assert classify([120, 120, 180, 180], named, [other]) == "off" and classify(None, named, []) == "nobox"
    # two wrong boxes below every right one: refusing them keeps all right boxes
    rows = [{"class": c, "scores": {"s": v}} for c, v in
            [("wrong", 0.1), ("wrong", 0.2), ("right", 0.3), ("off", 0.35), ("right", 0.4), ("right", 0.9)]]
    assert [kept for _, kept, _ in thresholds(rows, "s")] == [1.0, 1.0, 1.0, 1.0]
    # a wrong box above every right one: letting none through refuses every right box
    rows.append({"class": "wrong", "scores": {"s": 0.95}})
    got = thresholds(rows, "s")
    assert got[-1][1] == 0.0 and got[0][1] == 1.0  # at most half of 3 wrong: refuse the two lowest


def test_grounding_second_looks(tiny_ckpt):
    """The name check's one teacher-forced pass rates greedy's own tokens with greedy's own
    step logits (its mask is the greedy loop's); rivals are the names one word away; the
    crop windows stay inside the image."""
    import torch
    from PIL import Image
    from vcot.grounding import forced_logprobs, rivals, window
    from vcot.reference import ReferenceOptions, load_reference, siglip_pixels, turn1_ids
    assert rivals("red cup", ["ball", "cup"], ["blue", "red"]) == ["red ball", "blue cup"]
    assert rivals("cup", ["ball", "cup"], ["blue", "red"]) == ["ball"]
    assert window((0, 0, 20, 20), 104, 416) == (0, 0, 208, 208)
    assert window((400, 100, 416, 140), 104, 416) == (208, 16, 416, 224)
    ref = load_reference(tiny_ckpt, ReferenceOptions())
    feats = ref.encode_images(siglip_pixels(Image.new("RGB", (416, 416), (90, 120, 60)))[None])
    new, logits = ref.greedy(turn1_ids(ref.tokenizer, ref.ids, "cup", feats.shape[1]), feats, 4)
    forced = forced_logprobs(ref, "cup", feats, new)
    assert forced.shape[0] == len(new)
    for row, lg in zip(forced, logits):
        assert torch.allclose(row, torch.log_softmax(lg.double(), -1), atol=1e-4)


def test_grounding_study_runs_on_a_dataset(jsonl_data, tiny_ckpt, tmp_path, capsys):
    from vcot.grounding import main as grounding_main
    grounding_main(["--checkpoint", str(tiny_ckpt), "--dataset", str(jsonl_data), "--json", str(tmp_path / "r.jsonl")])
    rows = [json.loads(x) for x in (tmp_path / "r.jsonl").read_text().splitlines()]
    assert len(rows) == 24 and {r["class"] for r in rows} <= {"right", "wrong", "off", "nobox"}
    # (random weights: the argmax need not be a <loc> token, whose mass is then 0)
    assert all(0 <= r["scores"][k] <= 1 + 1e-9 for r in rows if r["scores"] for k in ("min p", "min mass"))
    assert "| score |" in capsys.readouterr().out


def test_finetuning_reads_head_and_mask_from_the_checkpoint(jsonl_data, tmp_path):
    """Fine-tuning needs no --head or --mask: the checkpoint says what it is (issue 35: train.py's
    default --head mlp failed on the shipped LM-head sees-fast with a traceback); a flag that
    contradicts it is refused in one line that names the fix."""
    common = ("--data", str(jsonl_data), "--steps", "1", "--batch", "2", "--val-fraction", "0")
    lm = run_train("--init", "preset:tiny", "--head", "lm", "--mask", "causal", "--train", "all",
                   "--out", str(tmp_path / "lm"), *common)
    ft = run_train("--init", str(lm), "--out", str(tmp_path / "ft"), *common)
    trained = json.loads((ft / "config.json").read_text())["graspd_training"]
    assert (trained["head"], trained["mask"]) == ("lm", "causal")
    run_train("--init", str(lm), "--head", "lm", "--mask", "causal", "--out", str(tmp_path / "same"), *common)
    with pytest.raises(SystemExit, match=r"^train: --head mlp: .* has the LM head .*; drop --head"):
        run_train("--init", str(lm), "--head", "mlp", "--out", str(tmp_path / "x"), *common)
    with pytest.raises(SystemExit, match=r"^train: --mask prefix_bidirectional: .* trained with the causal mask"):
        run_train("--init", str(lm), "--mask", "prefix_bidirectional", "--out", str(tmp_path / "y"), *common)
    # The shipped default model is an LM-head checkpoint trained with the prefix mask.
    shipped = argparse.Namespace(init=str(Path(__file__).parents[2] / "models/trained/sees-fast"), head=None, mask=None)
    train.resolve_from_init(shipped, scratch=False)
    assert (shipped.head, shipped.mask) == ("lm", "prefix_bidirectional")
