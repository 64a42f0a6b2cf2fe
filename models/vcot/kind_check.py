"""The kind check: a small crop classifier that tells what kind of object a box shows, and
its colour.

Why it exists: the VCoT model sometimes grounds a name on a neighbour (in the simulated cell's
eye-to-hand trials, "ball" on a yellow cup seen obliquely) and is as sure of it as of a right
box, and its own second look repeats the mistake; no check built on the same model separated
those boxes (docs/trained-model.md). This classifier is trained apart from it, on the
working image at full resolution around the box (the VCoT model sees the whole scene as 8 x 8
patches), so its errors are not the model's. graspd runs it on the model's detect box and
refuses the command when the box does not look like the kind the operator named.

The exported package is one TorchScript module and a manifest:

    forward(crop: uint8 [3, H, W]) -> float32 [K + C]
        (probabilities over manifest["kinds"], then, apart, over manifest["colours"])

The crop is cut by the caller (graspd's Rust, or `square_crop` here, which agree pixel for
pixel: integer indices, zeros outside the image); resizing and normalising happen inside the
module, so training and graspd feed it the same numbers.

Commands (`python models/train_kind_check.py --help`):

    extract: labels.jsonl datasets and a cell's labels (CVAT XML) -> a crop cache (.pt): jittered
             boxes of every label, and "none" boxes: on the bare table, and on each distractor
             scenes.jsonl lists; a cell's object names become kinds and colours
    train:   the cache -> weights (weights.safetensors, config.json with the held-out accuracy per kind)
    export:  weights -> package (kind_check.pt, manifest.json), checked against the Python module
    sweep:   a trial run recorded with threshold 0 -> what each threshold would have refused
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import random
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from PIL import Image
from safetensors.torch import load_file, save_file

FORMAT = "graspd-kind-check-1"
NONE = "none"
#: The side the module resizes every crop to.
INPUT = 48
#: The crop is the box's longer side grown by this much on each side, so the classifier sees
#: the object's outline and a little table.
MARGIN = 0.15


def crop_window(box: tuple[int, int, int, int], margin: float = MARGIN) -> tuple[int, int, int]:
    """The square crop of an inclusive working-image box: (x0, y0, side). graspd computes the
    same integers (src/model/kind_check.rs, `crop_window`): floor(v + 0.5) rounding, no
    banker's rounding."""
    x1, y1, x2, y2 = box
    w, h = x2 - x1 + 1, y2 - y1 + 1
    side = max(8, int(math.floor(max(w, h) * (1.0 + 2.0 * margin) + 0.5)))
    cx, cy = (x1 + x2 + 1) / 2.0, (y1 + y2 + 1) / 2.0
    return int(math.floor(cx - side / 2.0 + 0.5)), int(math.floor(cy - side / 2.0 + 0.5)), side


def square_crop(img: np.ndarray, box: tuple[int, int, int, int], margin: float = MARGIN) -> torch.Tensor:
    """uint8 [3, side, side]: the crop of an HxWx3 uint8 image, zeros where it leaves the image."""
    x0, y0, side = crop_window(box, margin)
    h, w = img.shape[:2]
    out = np.zeros((side, side, 3), dtype=np.uint8)
    sx0, sy0, sx1, sy1 = max(0, x0), max(0, y0), min(w, x0 + side), min(h, y0 + side)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = img[sy0:sy1, sx0:sx1]
    return torch.from_numpy(out).permute(2, 0, 1).contiguous()


def resize_input(crop: torch.Tensor, size: int = INPUT) -> torch.Tensor:
    """uint8 [3, H, W] -> float [1, 3, size, size] in [-1, 1] (what the network reads). The
    exported module calls it too (TorchScript compiles it with the module)."""
    x = crop.unsqueeze(0).to(torch.float32)
    x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
    return x / 127.5 - 1.0


class KindNet(nn.Module):
    """Five 3x3 convolutions (batch-normed, strided down to 6x6), global average, one linear
    layer: 0.2 M parameters, ~1 ms a crop on one core."""

    def __init__(self, kinds: int, colours: int = 0, width: int = 32):
        super().__init__()
        w = width
        chans = [(3, w, 2), (w, 2 * w, 2), (2 * w, 2 * w, 1), (2 * w, 4 * w, 2), (4 * w, 4 * w, 1)]
        layers: list[nn.Module] = []
        for cin, cout, stride in chans:
            layers += [nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]
        self.features = nn.Sequential(*layers)
        # One layer, two softmaxes: the kinds' logits, then the colours'.
        self.head = nn.Linear(4 * w, kinds + colours)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [N, 3, INPUT, INPUT] -> logits [N, K + C]
        return self.head(self.features(x).mean(dim=(2, 3)))


class KindCheckModule(nn.Module):
    """The exported interface: one uint8 crop in, probabilities out."""

    def __init__(self, net: KindNet, kinds: int):
        super().__init__()
        self.net = net
        self.size: int = INPUT
        self.kinds: int = kinds

    def forward(self, crop: torch.Tensor) -> torch.Tensor:
        z = self.net(resize_input(crop, self.size))[0]
        return torch.cat([torch.softmax(z[: self.kinds], dim=0), torch.softmax(z[self.kinds:], dim=0)])


def probabilities(net: KindNet, x: torch.Tensor, kinds: int) -> torch.Tensor:
    """What the exported module answers, from the network's logits [N, K + C]."""
    z = net(x)
    return torch.cat([torch.softmax(z[:, :kinds], dim=-1), torch.softmax(z[:, kinds:], dim=-1)], dim=-1)


# ---------------------------------------------------------------------------------------------
# extract


def _jittered(box: list[int], rng: random.Random, size: int) -> tuple[int, int, int, int]:
    """A box near the labelled one, as the VCoT model's boxes are (89 % of seen boxes have
    IoU >= 0.5 with the label): each side scaled by up to 1.35x either way, the centre moved
    by up to 20 % of the box."""
    x1, y1, x2, y2 = box
    w, h = x2 - x1 + 1, y2 - y1 + 1
    cx = (x1 + x2 + 1) / 2 + rng.uniform(-0.2, 0.2) * w
    cy = (y1 + y2 + 1) / 2 + rng.uniform(-0.2, 0.2) * h
    w *= math.exp(rng.uniform(-0.3, 0.3))
    h *= math.exp(rng.uniform(-0.3, 0.3))
    nx1, ny1 = int(max(0, cx - w / 2)), int(max(0, cy - h / 2))
    nx2, ny2 = int(min(size - 1, cx + w / 2)), int(min(size - 1, cy + h / 2))
    return nx1, ny1, max(nx1 + 3, nx2), max(ny1 + 3, ny2)


def _iou(a, b) -> float:
    ix = max(0, min(a[2], b[2]) - max(a[0], b[0]) + 1)
    iy = max(0, min(a[3], b[3]) - max(a[1], b[1]) + 1)
    inter = ix * iy
    area = lambda r: (r[2] - r[0] + 1) * (r[3] - r[1] + 1)  # noqa: E731
    return inter / float(area(a) + area(b) - inter)


def _stored(img: np.ndarray, box) -> np.ndarray:
    """A crop as the cache keeps it: resized to INPUT, uint8 [3, INPUT, INPUT] (a quarter of the
    float). numpy, not torch: worker processes would pass tensors as shared-memory descriptors,
    one per crop, and run out of them."""
    return resize_input(square_crop(img, box))[0].add(1.0).mul(127.5).round().clamp(0, 255).to(torch.uint8).numpy()


def _scene_crops(job) -> list[tuple[np.ndarray, str, str]]:
    root, image, labels, clutter, jitters, seed = job
    torch.set_num_threads(1)
    img = np.asarray(Image.open(Path(root) / image).convert("RGB"))
    return _crops(img, labels, clutter, jitters, seed)


def _crops(img: np.ndarray, labels: list[dict], clutter: list[dict], jitters: int, seed: int):
    """One working image's crops: each label's box and `jitters - 1` jittered ones (its kind and
    colour), a box on the bare table, and each distractor's (both "none")."""
    size = img.shape[0]
    rng = random.Random(seed)
    out = []
    boxes = [lab["box"] for lab in labels]
    for lab in labels:
        for j in range(jitters):
            box = tuple(lab["box"]) if j == 0 else _jittered(lab["box"], rng, size)
            out.append((_stored(img, box), lab["kind"], lab.get("colour") or NONE))
    # One box on the bare table per scene, sized like a label's, overlapping none (a box the
    # model drew on nothing must not look like the named kind).
    for _ in range(20):
        ref = rng.choice(boxes)
        w, h = ref[2] - ref[0] + 1, ref[3] - ref[1] + 1
        x1, y1 = rng.randrange(0, max(1, size - w)), rng.randrange(0, max(1, size - h))
        cand = (x1, y1, x1 + w - 1, y1 + h - 1)
        if all(_iou(cand, b) < 0.02 for b in boxes):
            out.append((_stored(img, cand), NONE, NONE))
            break
    # Distractors (plate, book, pillar) are no kind a command names: the model sometimes boxes
    # one (a dark pillar for "marker"), and the check must not take it for the named kind.
    for c in clutter:
        for j in range(jitters):
            box = tuple(c["box"]) if j == 0 else _jittered(c["box"], rng, size)
            out.append((_stored(img, box), NONE, NONE))
    return out


#: Colour words a cell's object names may start with ("red cup"): the kind check learns them as
#: its colours and the rest of the name's last word as the kind, as graspd's commands name them.
COLOUR_WORDS = ("red", "green", "blue", "yellow", "orange", "purple", "pink", "white", "black", "grey", "gray",
                "brown", "cyan", "magenta", "silver", "gold")


def kind_and_colour(name: str) -> tuple[str, str | None]:
    """A cell's object name as the kind check's classes: its last word is the kind ("tennis ball"
    -> ball), a colour word before it the colour ("red cup" -> red). graspd's daemon finds the
    kind and colour a command names word by word (src/model/kind_check.rs, named_kind), so
    each is one word."""
    words = name.lower().split()
    if not words:
        raise ValueError("an empty object name")
    colour = next((w for w in words[:-1] if w in COLOUR_WORDS), None)
    return words[-1], colour


def _label_crops(job) -> list[tuple[np.ndarray, str, str]]:
    targets, jitters, seed = job
    torch.set_num_threads(1)
    img = np.asarray(targets[0].working().convert("RGB"))
    size = img.shape[0]
    labels = []
    for t in targets:
        kind, colour = (t.kind, t.colour) if t.kind else kind_and_colour(t.object)
        x1, y1, x2, y2 = t.box  # working pixels, continuous ends -> the inclusive pixels they cover
        box = [max(0, int(round(x1))), max(0, int(round(y1))), min(size - 1, int(round(x2)) - 1),
               min(size - 1, int(round(y2)) - 1)]
        labels.append({"box": box, "kind": kind, "colour": colour})
    return _crops(img, labels, [], jitters, seed)


def _clutter(d: Path) -> dict[str, list[dict]]:
    """Each scene's distractor boxes (scenes.jsonl `clutter`, docs/sim-dataset.md) by image;
    none for a dataset written before graspd listed them."""
    p = d / "scenes.jsonl"
    if not p.exists():
        return {}
    by_image = {}
    for line in p.read_text().splitlines():
        s = json.loads(line)
        by_image[f"images/{s['scene']}.png"] = s.get("clutter", [])
    return by_image


def extract(datasets: list[Path], out: Path, jitters: int, seed: int, jobs: int,
            labels: list[str] = (), roi: str = "top_left", images: Path | None = None) -> None:
    """Crops of `datasets` (graspd's labels.jsonl folders, with their distractors) and of `labels`
    (any models/train.py data spec: a cell's CVAT XML, read with the cell's `roi`), in one cache:
    a cell's kind check keeps the simulated kinds by naming their datasets too, or drops them."""
    from .train_data import read_any

    work = []
    for di, d in enumerate(datasets):
        by_image: dict[str, list[dict]] = {}
        for line in (d / "labels.jsonl").read_text().splitlines():
            lab = json.loads(line)
            by_image.setdefault(lab["image"], []).append(lab)
        clutter = _clutter(d)
        for i, (image, labs) in enumerate(sorted(by_image.items())):
            work.append((str(d), image, labs, clutter.get(image, []), jitters, seed * 1_000_003 + di * 100_000 + i))
    label_work = []
    for li, spec in enumerate(labels):
        by_frame: dict[Path, list] = {}
        for t in read_any(spec, roi, images):
            by_frame.setdefault(t.image, []).append(t)
        for i, (_, ts) in enumerate(sorted(by_frame.items())):
            label_work.append((ts, jitters, seed * 1_000_003 + (len(datasets) + li) * 100_000 + i))
    t = time.time()
    crops, kinds, colours = [], [], []
    with ProcessPoolExecutor(jobs) as pool:
        results = itertools.chain(pool.map(_scene_crops, work, chunksize=64),
                                  pool.map(_label_crops, label_work, chunksize=8))
        for n, res in enumerate(results):
            for c, k, col in res:
                crops.append(c)
                kinds.append(k)
                colours.append(col)
            if n % 2000 == 0:
                print(f"extract: {n}/{len(work) + len(label_work)} images, {len(crops)} crops, "
                      f"{time.time() - t:.0f} s", flush=True)
    names = sorted(set(kinds) - {NONE}) + [NONE]
    n_clutter = sum(len(w[3]) for w in work)
    index = {k: i for i, k in enumerate(names)}
    y = torch.tensor([index[k] for k in kinds])
    # Colours are learnt only where a label names one: the bare table has none.
    cnames = sorted(set(colours) - {NONE})
    cindex = {c: i for i, c in enumerate(cnames)}
    yc = torch.tensor([cindex.get(c, -100) for c in colours])
    # Held-out by scene image: the last 2 % of the images, not the last crops of a shuffled set.
    torch.save({"kinds": names, "colours": cnames, "x": torch.from_numpy(np.stack(crops)), "y": y, "yc": yc,
                "images": len(work) + len(label_work)}, out)
    counts = {k: int((y == i).sum()) for k, i in index.items()}
    print(f"extract: {len(crops)} crops from {len(work) + len(label_work)} images ({n_clutter} distractors) "
          f"in {time.time() - t:.0f} s "
          f"-> {out}; {counts}")


# ---------------------------------------------------------------------------------------------
# train


def _augment(x: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """Mirror and brightness: the kinds do not depend on either."""
    flip = torch.rand(x.shape[0], generator=g) < 0.5
    x = torch.where(flip[:, None, None, None], x.flip(3), x)
    gain = 1.0 + 0.15 * (torch.rand(x.shape[0], 1, 1, 1, generator=g) * 2 - 1)
    return ((x + 1.0) * gain - 1.0).clamp(-1.0, 1.0)


def init_from(net: KindNet, weights_dir: Path, kinds: list[str], colours: list[str]) -> list[str]:
    """Starts `net` from a trained kind check (a cell's commissioning fine-tunes the shipped one
    instead of learning crops from a few hundred frames): its convolutions always, its head only
    where the kinds and colours are the same lists (a cell with other names learns its own head).
    Returns what was taken."""
    meta = json.loads((weights_dir / "config.json").read_text())
    from safetensors.torch import load_file

    sd = load_file(str(weights_dir / "weights.safetensors"))
    if meta.get("width") != net.head.in_features // 4:
        raise SystemExit(f"--init {weights_dir}: width {meta.get('width')}, this run's is {net.head.in_features // 4}")
    same_head = meta.get("kinds") == kinds and meta.get("colours") == colours
    take = {k: v for k, v in sd.items() if same_head or not k.startswith("head.")}
    net.load_state_dict(take, strict=False)
    return sorted({k.split(".")[0] for k in take})


def train(cache: Path, out: Path, epochs: int, batch: int, lr: float, seed: int, width: int,
          init: Path | None = None) -> dict:
    torch.manual_seed(seed)
    data = torch.load(cache)
    kinds, colours, x, y, yc = data["kinds"], data["colours"], data["x"], data["y"], data["yc"]
    n = len(y)
    held = max(1, n // 50)
    # The cache lists crops image by image, so its tail is whole held-out scenes.
    xtr, ytr, yctr, xte, yte, ycte = x[:-held], y[:-held], yc[:-held], x[-held:], y[-held:], yc[-held:]
    net = KindNet(len(kinds), len(colours), width)
    if init is not None:
        print(f"train: starting from {init} ({', '.join(init_from(net, init, kinds, colours))})", flush=True)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    batch = max(1, min(batch, len(ytr)))  # a cell's few frames may hold fewer crops than a batch
    steps = epochs * (len(ytr) // batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    g = torch.Generator().manual_seed(seed)
    log = []
    t = time.time()
    step = 0
    for epoch in range(epochs):
        net.train()
        perm = torch.randperm(len(ytr), generator=g)
        for i in range(0, len(perm) - batch + 1, batch):
            idx = perm[i:i + batch]
            xb = _augment(xtr[idx].to(torch.float32) / 127.5 - 1.0, g)
            z = net(xb)
            loss = F.cross_entropy(z[:, :len(kinds)], ytr[idx], label_smoothing=0.05)
            if colours:
                loss = loss + F.cross_entropy(z[:, len(kinds):], yctr[idx], label_smoothing=0.05, ignore_index=-100)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            if step % 500 == 0:
                print(f"train: epoch {epoch} step {step}/{steps} loss {loss.item():.3f} {time.time() - t:.0f} s", flush=True)
        acc, per_kind, cacc = evaluate(net, xte, yte, ycte, kinds)
        log.append({"epoch": epoch, "held_out_accuracy": acc, "per_kind": per_kind, "colour_accuracy": cacc,
                    "seconds": time.time() - t})
        print(f"train: epoch {epoch} held-out accuracy {acc:.4f} colour {cacc:.4f} {per_kind}", flush=True)
    out.mkdir(parents=True, exist_ok=True)
    save_file(net.state_dict(), str(out / "weights.safetensors"))
    meta = {"format": FORMAT, "kinds": kinds, "colours": colours, "width": width, "input": INPUT, "margin": MARGIN,
            "cache_crops": n, "held_out_crops": held, "epochs": epochs, "batch": batch, "lr": lr, "seed": seed,
            "init": str(init) if init is not None else None, "log": log}
    (out / "config.json").write_text(json.dumps(meta, indent=1) + "\n")
    return meta


@torch.no_grad()
def evaluate(net: KindNet, x: torch.Tensor, y: torch.Tensor, yc: torch.Tensor, kinds: list[str]):
    """Kind accuracy, per kind, and colour accuracy (over crops with a colour)."""
    net.eval()
    k = len(kinds)
    z = torch.cat([net(x[i:i + 512].to(torch.float32) / 127.5 - 1.0) for i in range(0, len(y), 512)])
    pred = z[:, :k].argmax(-1)
    per = {n: round(float((pred[y == i] == i).float().mean()), 4) for i, n in enumerate(kinds) if (y == i).any()}
    has = yc >= 0
    cacc = float((z[has, k:].argmax(-1) == yc[has]).float().mean()) if has.any() and z.shape[1] > k else float("nan")
    return float((pred == y).float().mean()), per, cacc


# ---------------------------------------------------------------------------------------------
# export


def load_net(weights_dir: Path) -> tuple[KindNet, dict]:
    meta = json.loads((weights_dir / "config.json").read_text())
    if meta.get("format") != FORMAT:
        raise SystemExit(f"{weights_dir}/config.json: format {meta.get('format')!r}, expected {FORMAT!r}")
    net = KindNet(len(meta["kinds"]), len(meta.get("colours", [])), meta["width"])
    net.load_state_dict(load_file(str(weights_dir / "weights.safetensors")))
    return net.eval(), meta


#: The verify cases' boxes on `pattern_image()`: inside, over two edges, thin, tiny.
VERIFY_BOXES = [(100, 120, 180, 170), (380, 0, 415, 30), (0, 200, 12, 330), (200, 200, 203, 203)]


def pattern_image(size: int = 416) -> np.ndarray:
    """The verify cases' image: integer arithmetic graspd repeats exactly
    (src/model/kind_check.rs `pattern_image`)."""
    y, x = np.mgrid[0:size, 0:size].astype(np.int64)
    return np.stack([(x * 7 + y * 3) % 256, (x * 5 + y * 11) % 256, (x * x + 3 * y) % 256], -1).astype(np.uint8)


def export(weights_dir: Path, out: Path) -> None:
    net, meta = load_net(weights_dir)
    module = torch.jit.script(KindCheckModule(net, len(meta["kinds"])).eval())
    # The check: the scripted module against the Python one on crops of odd sizes.
    g = torch.Generator().manual_seed(0)
    for h, w in [(40, 40), (97, 97), (300, 300), (17, 17)]:
        crop = torch.randint(0, 256, (3, h, w), generator=g, dtype=torch.uint8)
        with torch.no_grad():
            a = module(crop)
            b = probabilities(net, resize_input(crop), len(meta["kinds"]))[0]
        if not torch.allclose(a, b, atol=1e-6):
            raise SystemExit(f"export: the scripted module disagrees with the Python one on a {h}x{w} crop")
    # What graspd checks when it loads the package: its crop of these boxes through this module
    # must give these probabilities.
    img = pattern_image()
    verify = []
    for box in VERIFY_BOXES:
        with torch.no_grad():
            p = module(square_crop(img, box))
        verify.append({"box": list(box), "probabilities": [round(float(v), 7) for v in p]})
    out.mkdir(parents=True, exist_ok=True)
    module.save(str(out / "kind_check.pt"))
    manifest = {"format": FORMAT, "kinds": meta["kinds"], "colours": meta.get("colours", []), "none": NONE, "input": INPUT, "margin": MARGIN,
                "verify": verify,
                "module": "kind_check.pt", "parameters": sum(p.numel() for p in net.parameters()),
                "trained": {k: meta[k] for k in ("cache_crops", "epochs", "seed") if k in meta},
                "held_out_accuracy": meta["log"][-1]["held_out_accuracy"] if meta.get("log") else None}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    print(f"export: {out} ({manifest['parameters']} parameters, kinds {meta['kinds']})")


def random_weights(out: Path, kinds: list[str], seed: int = 0, width: int = 8, colours: list[str] | None = None) -> None:
    """A random-weight classifier folder (the tests' fixture): config.json + weights.safetensors."""
    torch.manual_seed(seed)
    colours = colours or []
    net = KindNet(len(kinds), len(colours), width)
    out.mkdir(parents=True, exist_ok=True)
    save_file(net.state_dict(), str(out / "weights.safetensors"))
    (out / "config.json").write_text(json.dumps({"format": FORMAT, "kinds": kinds, "colours": colours, "width": width,
                                                 "input": INPUT, "margin": MARGIN}, indent=1) + "\n")


def _decisive(look: dict) -> float:
    """The probability a threshold is held to: the named kind's, or the named colour's if lower."""
    colour = look.get("colour")
    return min(look["p_named"], colour["p_named"]) if colour else look["p_named"]


def sweep(trials: Path, thresholds: list[float]) -> list[dict]:
    """What each threshold would have done to a `graspd sim trial --json` run made with the
    kind check recording only (`kind_check_min_probability = 0`): a first look below the
    threshold is refused with the arm still, so its success or wrong grasp drops out; every
    other command ends as it did. (A missed grasp's retry looks again; its second look is the
    one recorded, so retried commands are approximate.)"""
    r = json.loads(trials.read_text())["results"]
    rows = []
    for t in thresholds:
        refused = [x for x in r if x.get("kind_check") and _decisive(x["kind_check"]) < t]
        ids = {x["trial"] for x in refused}
        kept = [x for x in r if x["trial"] not in ids]
        rows.append({"threshold": t, "trials": len(r), "success": sum(x["success"] for x in kept),
                     "wrong_object": sum(x["wrong_object"] for x in kept), "kind_refused": len(refused),
                     "right_refused": sum(x["success"] for x in refused),
                     "wrong_refused": [x["trial"] for x in refused if x["wrong_object"]]})
    return rows


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("extract", help="labels.jsonl datasets and a cell's labels -> crop cache")
    e.add_argument("--dataset", type=Path, action="append", default=[],
                   help="a graspd sim dataset folder (labels.jsonl, scenes.jsonl's distractors); repeatable")
    e.add_argument("--labels", action="append", default=[],
                   help="a cell's labels, any models/train.py --data spec (CVAT XML, labels.jsonl, "
                        "Grasp-Anything); each object name's last word is a kind, a colour word before it "
                        "a colour; repeatable")
    e.add_argument("--roi", default="top_left", help="the cell's geometry.roi, for CVAT frames")
    e.add_argument("--images", type=Path, help="folder of the CVAT XML's frames (default: beside the XML)")
    e.add_argument("--out", type=Path, required=True)
    e.add_argument("--jitters", type=int, default=3, help="crops per label: the label's box and this many - 1 jittered")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--jobs", type=int, default=2)
    t = sub.add_parser("train", help="crop cache -> weights")
    t.add_argument("--cache", type=Path, required=True)
    t.add_argument("--out", type=Path, required=True)
    t.add_argument("--epochs", type=int, default=4)
    t.add_argument("--batch", type=int, default=128)
    t.add_argument("--lr", type=float, default=3e-3)
    t.add_argument("--width", type=int, default=32)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=2)
    t.add_argument("--init", type=Path, help="a trained kind check's weights folder to start from (its head too "
                                             "where the kinds and colours are the same)")
    x = sub.add_parser("export", help="weights -> package")
    x.add_argument("--weights", type=Path, required=True)
    x.add_argument("--out", type=Path, required=True)
    w = sub.add_parser("sweep", help="a trial run recorded with threshold 0 -> each threshold's figures")
    w.add_argument("--trials", type=Path, required=True)
    w.add_argument("--thresholds", type=float, nargs="+", default=[0.02, 0.05, 0.1, 0.2, 0.3, 0.5])
    a = p.parse_args(argv)
    if a.cmd == "extract":
        if not a.dataset and not a.labels:
            p.error("extract: give --dataset, --labels or both")
        extract(a.dataset, a.out, a.jitters, a.seed, a.jobs, a.labels, a.roi, a.images)
    elif a.cmd == "train":
        torch.set_num_threads(a.threads)
        train(a.cache, a.out, a.epochs, a.batch, a.lr, a.seed, a.width, a.init)
    elif a.cmd == "export":
        export(a.weights, a.out)
    elif a.cmd == "sweep":
        print("| threshold | success | wrong object | refused by the kind check | of them right | wrong refused (trials) |")
        print("|---|---|---|---|---|---|")
        for row in sweep(a.trials, a.thresholds):
            n = row["trials"]
            print(f"| {row['threshold']} | {100 * row['success'] / n:.1f} % | {row['wrong_object']} | "
                  f"{row['kind_refused']} | {row['right_refused']} | {row['wrong_refused']} |")


if __name__ == "__main__":
    main()
