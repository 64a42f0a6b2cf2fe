"""Training data for models/train.py: three label readers and the official sample recipe.

Readers (each returns `Target`s: one labelled object in one image, in working-image pixels):

* `read_labels_jsonl(DIR)`: graspd's own dataset layout (`graspd sim dataset` writes it):
  DIR/labels.jsonl, one object per line, `{"id", "image", "object", "box": [x1,y1,x2,y2],
  "grasps": [[x,y,w,h,theta_deg], ...], ...}`, boxes and grasps already in the 416 working image.
* `read_grasp_anything(DIR, split_csv)`: the Grasp-Anything / VCoT-GraspSet layout (spec §8.1):
  image/<scene>.jpg, mask/<id>.npy (box = the mask's inclusive extent), grasp_label_positive/<id>.pt
  (rows quality, x, y, w, h, theta), split CSV `<scene>_<k>,object,description`.
* `read_cvat(XML, images)`: CVAT XML as the official real-world set has it (training doc §5):
  `<box label xtl ytl xbr ybr>` per object, grasps as a `grasp_label="x y w h θ"` attribute (or a
  CVAT 1.1 `<attribute name="grasp_label">` child) on `box`/`polygon` elements, and CVAT 1.1 rotated
  boxes read as grasp rectangles (w = the box's x side = the gripper opening, θ = `rotation`): any
  box with a `rotation` attribute, labelled with its object's name, or a box labelled `grasp` with an
  `<attribute name="object">` child. Coordinates are the recorded
  frame's; they are mapped into the working image exactly as graspd's inference maps a frame
  (src/geometry/working.rs: the configured square ROI, then a scale of 416/side).

Samples (training doc §1): per object one MLP (or LM) grasp sample with the crop of W around the
GROUND-TRUTH box by the §3 rule, and a detect sample for a seeded fraction `bbox_ratio` of objects.
"""

from __future__ import annotations

import csv
import json
import math
import random
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from .common import ANGLE_BINS, LOC_COUNT, NUM_ACTION_TOKENS, NUM_IMAGE_TOKENS, WORKING_SIZE, TokenIds
from .reference import (IMAGE_MEAN, IMAGE_STD, crop_region, encode_text, siglip_pixels, siglip_resize,
                        working_image)

IGNORE = -100  # CrossEntropy's ignore_index: every position that is not part of a suffix


class LabelError(ValueError):
    """A label file that cannot be read; the message names the file (and line or element)."""


@dataclass
class Target:
    """One labelled object in one image. Box (x1, y1, x2, y2) and grasps (x, y, w, h, theta_deg)
    in working-image (416) pixels; `image` is loaded and mapped to the working image on use."""

    image: Path
    object: str
    box: tuple[float, float, float, float]
    grasps: list[tuple[float, float, float, float, float]]
    roi: tuple[int, int, int] | None = None  # (x0, y0, side) of the frame; None: working_image()'s rule
    id: str = ""
    kind: str | None = None  # graspd's labels carry the object's kind and colour (--absent-ratio)
    colour: str | None = None

    def working(self) -> Image.Image:
        img = Image.open(self.image)
        if self.roi is None:
            return working_image(img)
        x0, y0, side = self.roi
        img = img.convert("RGB").crop((x0, y0, x0 + side, y0 + side))
        if side != WORKING_SIZE:
            img = img.resize((WORKING_SIZE, WORKING_SIZE), Image.Resampling.BICUBIC)
        return img


def _norm_theta(t: float) -> float:
    """Grasp angles are equivalent modulo 180; the targets and the metric use [0, 180)."""
    return float(t) % 180.0


# --- graspd's labels.jsonl -------------------------------------------------------------------
def read_labels_jsonl(folder: Path) -> list[Target]:
    folder = Path(folder)
    path = folder / "labels.jsonl" if folder.is_dir() else folder
    root = path.parent
    out: list[Target] = []
    with open(path) as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            where = f"{path}:{n}"
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise LabelError(f"{where}: not JSON ({e})") from None
            for key in ("image", "object", "box", "grasps"):
                if key not in rec:
                    raise LabelError(f"{where}: missing field {key!r}")
            box = tuple(float(v) for v in rec["box"])
            if len(box) != 4 or not (box[2] > box[0] and box[3] > box[1]):
                raise LabelError(f"{where}: field 'box' must be [x1, y1, x2, y2] with x2 > x1 and y2 > y1, got {rec['box']}")
            grasps = []
            for g in rec["grasps"]:
                if len(g) != 5:
                    raise LabelError(f"{where}: field 'grasps' rows must be [x, y, w, h, theta_deg], got {g}")
                grasps.append((*map(float, g[:4]), _norm_theta(g[4])))
            if not grasps:
                raise LabelError(f"{where}: field 'grasps' is empty")
            out.append(Target(root / rec["image"], str(rec["object"]), box, grasps, id=str(rec.get("id", n)),
                              kind=rec.get("kind"), colour=rec.get("colour")))
    if not out:
        raise LabelError(f"{path}: no labelled objects")
    return out


# --- Grasp-Anything layout ---------------------------------------------------------------------
def read_grasp_anything(folder: Path, split: Path | None = None) -> list[Target]:
    folder = Path(folder)
    split = split or folder / "split" / "test.csv"
    out: list[Target] = []
    with open(split, newline="") as f:
        for n, row in enumerate(csv.reader(f), 1):
            if not row:
                continue
            if len(row) < 2:
                raise LabelError(f"{split}:{n}: expected `id,object,description`")
            gid, obj = row[0].strip(), row[1]
            scene = gid.rsplit("_", 1)[0]
            m = np.load(folder / "mask" / f"{gid}.npy")
            ys, xs = np.nonzero(m)
            if len(xs) == 0:
                continue  # VCoT drops empty masks (§8.2)
            t = torch.as_tensor(torch.load(folder / "grasp_label_positive" / f"{gid}.pt", weights_only=True),
                                dtype=torch.float64).reshape(-1, 6)
            grasps = [(r[1], r[2], r[3], r[4], _norm_theta(r[5])) for r in t.tolist()]
            if not grasps:
                continue
            box = (float(xs.min()), float(ys.min()), float(xs.max()), float(ys.max()))
            out.append(Target(folder / "image" / f"{scene}.jpg", obj, box, grasps, id=gid))
    return out


# --- CVAT XML ----------------------------------------------------------------------------------
def parse_roi(spec: str, width: int, height: int) -> tuple[int, int, int]:
    """(x0, y0, side) as src/geometry/working.rs computes it: top_left | centred | "x,y,side"."""
    m = min(width, height)
    if spec == "top_left":
        x0, y0, side = 0, 0, m
    elif spec == "centred":
        x0, y0, side = (width - m) // 2, (height - m) // 2, m
    else:
        try:
            x0, y0, side = (int(v) for v in spec.split(","))
        except ValueError:
            raise LabelError(f"roi {spec!r}: expected top_left, centred or x,y,side") from None
    if side <= 0 or x0 + side > width or y0 + side > height:
        raise LabelError(f"roi x={x0} y={y0} side={side} does not fit in the {width}x{height} frame")
    return x0, y0, side


def _grasp_attr(el: ET.Element) -> str | None:
    if "grasp_label" in el.attrib:
        return el.attrib["grasp_label"]
    for a in el.findall("attribute"):
        if a.get("name") == "grasp_label":
            return (a.text or "").strip()
    return None


def read_cvat(xml: Path, images: Path | None = None, roi: str = "top_left",
              grasp_labels: tuple[str, ...] = ("grasp",), box_xml: Path | None = None) -> list[Target]:
    """CVAT XML -> Targets in the working image. `box_xml`: the official set's second file with
    the boxes (its images are matched by id); without it, boxes and grasps share one file.

    In CVAT's coordinates pixel i spans [i, i+1); graspd maps pixel centres by
    (u - x0 + 0.5)·s - 0.5 (working.rs), which in these continuous coordinates is (c - x0)·s.
    A grasp is matched to the box of the same label in the same image (the official loader's
    pairing); an object whose box leaves the ROI is refused with a reason, not silently clipped.
    """
    xml = Path(xml)
    images = Path(images) if images else xml.parent

    def load(p: Path) -> ET.Element:
        try:
            return ET.parse(p).getroot()
        except (ET.ParseError, OSError) as e:
            raise LabelError(f"{p}: {e}") from None

    roots = [load(xml)] + ([load(box_xml)] if box_xml else [])
    per_image: dict[str, dict] = {}
    for root, src in zip(roots, [xml, box_xml]):
        for im in root.iter("image"):
            key = im.get("id") or im.get("name")
            rec = per_image.setdefault(key, {"name": None, "size": None, "boxes": {}, "grasps": {}})
            if im.get("name"):
                rec["name"] = rec["name"] or im.get("name")
            try:
                rec["size"] = (int(im.get("width")), int(im.get("height")))
            except (TypeError, ValueError):
                raise LabelError(f"{src}: <image id={key}> needs integer width and height") from None
            for el in im:
                label = el.get("label", "")
                where = f"{src}: image {key} <{el.tag} label={label!r}>"
                g = _grasp_attr(el)
                try:
                    if g is not None:
                        v = [float(s) for s in g.replace(",", " ").split()]
                        if len(v) != 5:
                            raise LabelError(f"{where}: grasp_label must be 'x y w h theta', got {g!r}")
                        rec["grasps"].setdefault(label, []).append(tuple(v))
                    elif el.tag == "box" and (label in grasp_labels or "rotation" in el.attrib):
                        # CVAT 1.1 rotated box = a grasp rectangle of the object named by its label
                        # (or, for a `grasp` label, by its `object` attribute).
                        x1, y1, x2, y2 = (float(el.get(k)) for k in ("xtl", "ytl", "xbr", "ybr"))
                        obj = label
                        if label in grasp_labels:
                            obj = next((a.text.strip() for a in el.findall("attribute")
                                        if a.get("name") == "object" and a.text), None)
                            if obj is None:
                                raise LabelError(f"{where}: a {label!r} box needs an <attribute name=\"object\">")
                        rec["grasps"].setdefault(obj, []).append(
                            ((x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1, float(el.get("rotation", 0))))
                    elif el.tag == "box":
                        rec["boxes"][label] = tuple(float(el.get(k)) for k in ("xtl", "ytl", "xbr", "ybr"))
                except (TypeError, ValueError) as e:
                    raise LabelError(f"{where}: {e}") from None
    out: list[Target] = []
    for key, rec in per_image.items():
        name = rec["name"] or f"{int(key):04d}.jpg"
        W, H = rec["size"]
        x0, y0, side = parse_roi(roi, W, H)
        s = WORKING_SIZE / side
        for label, (bx1, by1, bx2, by2) in rec["boxes"].items():
            gs = rec["grasps"].get(label)
            if not gs:
                continue  # a box without a grasp trains nothing here
            if bx1 < x0 or by1 < y0 or bx2 > x0 + side or by2 > y0 + side:
                raise LabelError(f"{xml}: image {name}: the {label!r} box ({bx1},{by1},{bx2},{by2}) leaves the "
                                 f"working ROI x={x0} y={y0} side={side}: the model never sees it")
            box = ((bx1 - x0) * s, (by1 - y0) * s, (bx2 - x0) * s, (by2 - y0) * s)
            grasps = [((x - x0) * s, (y - y0) * s, w * s, h * s, _norm_theta(t)) for x, y, w, h, t in gs]
            out.append(Target(images / name, label, box, grasps, roi=(x0, y0, side), id=f"{name}:{label}"))
    if not out:
        raise LabelError(f"{xml}: no object has both a box and a grasp")
    return out


def read_any(spec: str, roi: str = "top_left", images: Path | None = None) -> list[Target]:
    """A --data argument: DIR with labels.jsonl | DIR with grasp_label_positive/ [:SPLIT.csv] |
    FILE.xml (CVAT; grasps and boxes in one file, or "GRASPS.xml+BOXES.xml")."""
    if spec.endswith(".xml") or ".xml+" in spec:
        parts = spec.split("+")
        return read_cvat(Path(parts[0]), images, roi, box_xml=Path(parts[1]) if len(parts) > 1 else None)
    path, _, split = spec.partition(":")
    p = Path(path)
    if (p / "labels.jsonl").exists() or p.suffix == ".jsonl":
        return read_labels_jsonl(p)
    if (p / "grasp_label_positive").is_dir():
        return read_grasp_anything(p, Path(split) if split else None)
    raise LabelError(f"{spec}: neither labels.jsonl, a Grasp-Anything folder nor a CVAT .xml")


# --- Samples (training doc §1) -----------------------------------------------------------------
@dataclass
class Sample:
    ids: list[int]
    labels: list[int]  # IGNORE or the id to predict at this position (not shifted)
    prefix_len: int  # positions [0, prefix_len) see each other both ways; later ones causally
    images: list[torch.Tensor]  # f32[3,224,224] each, in `<image>` slot order
    action: list[float] | None = None  # MLP grasp: [x/416, y/416, w/416, h/416, bin]
    kind: str = "detect"
    objectness: list[float] | None = None  # per patch of W (16 x 16, row-major): inside the box?


def _loc(v: float) -> int:
    return min(max(int(v * (LOC_COUNT - 1)), 0), LOC_COUNT - 1)


def box_locs(box: tuple[float, float, float, float]) -> list[int]:
    """PaliGemma order y1 x1 y2 x2, each int(v/416 * 1023) (§2.4)."""
    x1, y1, x2, y2 = box
    return [_loc(v / WORKING_SIZE) for v in (y1, x1, y2, x2)]


def int_box(box: tuple[float, float, float, float]) -> tuple[int, int, int, int]:
    return tuple(min(max(int(v), 0), WORKING_SIZE - 1) for v in box)  # type: ignore[return-value]


def angle_bin(theta: float) -> int:
    return min(int(_norm_theta(theta) // 10), ANGLE_BINS - 1)


def grasp_target(t: Target, rule: str) -> tuple[float, float, float, float, float]:
    """first: row 0 (the official rule; Grasp-Anything's best-scored row). central: the grasp nearest
    the box centre (labels without a quality order, e.g. several grasps along a marker)."""
    if rule == "first":
        return t.grasps[0]
    cx, cy = (t.box[0] + t.box[2]) / 2, (t.box[1] + t.box[3]) / 2
    return min(t.grasps, key=lambda g: (g[0] - cx) ** 2 + (g[1] - cy) ** 2)


def patch_objectness(box: tuple[float, float, float, float], n_img: int = NUM_IMAGE_TOKENS) -> list[float]:
    """1 for each of W's n_img ViT patches (16 x 16 at PaliGemma's 14 px) whose centre lies in the
    box, else 0; an object smaller than a patch marks the patch under its centre (--aux-objectness)."""
    side = int(round(math.sqrt(n_img)))
    step = WORKING_SIZE / side
    x1, y1, x2, y2 = box
    out = [1.0 if x1 <= (c + 0.5) * step <= x2 + 1 and y1 <= (r + 0.5) * step <= y2 + 1 else 0.0
           for r in range(side) for c in range(side)]
    if not any(out):
        r = min(int((y1 + y2 + 1) / 2 / step), side - 1)
        c = min(int((x1 + x2 + 1) / 2 / step), side - 1)
        out[r * side + c] = 1.0
    return out


def build_sample(t: Target, kind: str, tok, ids: TokenIds, head: str, W: Image.Image | None = None,
                 pix_w: torch.Tensor | None = None, target_rule: str = "first", n_img: int = NUM_IMAGE_TOKENS,
                 absent: str | None = None) -> Sample:
    """kind: detect | grasp | absent. The grasp target is row 0 of the object's grasps (the official
    rule) unless target_rule says otherwise (grasp_target). n_img: the model's `<image>` slots per
    image. absent: `detect {absent}` of an object that is not in t's image; the answer is `<eos>`."""
    W = W if W is not None else t.working()
    pix_w = pix_w if pix_w is not None else siglip_pixels(W)
    if kind == "absent":
        if absent is None:
            raise ValueError("an absent sample needs the absent object's name")
        prompt = [ids.image] * n_img + [ids.bos] + encode_text(tok, f"detect {absent}") + [ids.newline]
        return Sample(prompt + [ids.eos], [IGNORE] * len(prompt) + [ids.eos], len(prompt), [pix_w], kind="absent",
                      objectness=[0.0] * n_img)
    if kind == "detect":
        prompt = [ids.image] * n_img + [ids.bos] + encode_text(tok, f"detect {t.object}") + [ids.newline]
        suffix = [ids.loc0 + n for n in box_locs(t.box)] + [ids.eos]
        return Sample(prompt + suffix, [IGNORE] * len(prompt) + suffix, len(prompt), [pix_w], kind="detect",
                      objectness=patch_objectness(t.box, n_img))
    crop = siglip_pixels(W.crop(crop_region(int_box(t.box), W.width, W.height)))
    x, y, w, h, th = grasp_target(t, target_rule)
    base = [ids.image] * (2 * n_img) + [ids.bos] + encode_text(tok, f"grasp the {t.object}")
    if head == "mlp":
        prompt = base + [ids.action] * NUM_ACTION_TOKENS + [ids.newline]
        suffix = [ids.eos]  # the MLP sample's token loss is on <eos> alone (§1)
        action = [x / WORKING_SIZE, y / WORKING_SIZE, w / WORKING_SIZE, h / WORKING_SIZE, float(angle_bin(th))]
    else:
        prompt = base + [ids.newline]
        vals = [x / WORKING_SIZE, y / WORKING_SIZE, w / WORKING_SIZE, h / WORKING_SIZE, _norm_theta(th) / 180]
        suffix = [ids.loc0 + _loc(v) for v in vals] + [ids.eos]
        action = None
    return Sample(prompt + suffix, [IGNORE] * len(prompt) + suffix, len(prompt), [pix_w, crop], action, kind="grasp",
                  objectness=patch_objectness(t.box, n_img))


@dataclass
class SampleSet:
    """Every (target, kind) pair of a data set, with a bounded cache of the working images' pixels."""

    targets: list[Target]
    items: list[tuple[int, str]]
    tok: object
    ids: TokenIds
    head: str
    target_rule: str = "first"
    cache: dict = field(default_factory=dict)
    cache_limit: int = 4096
    image_tokens: int = NUM_IMAGE_TOKENS
    absent: dict = field(default_factory=dict)  # item index -> the absent object's name

    @staticmethod
    def make(targets: list[Target], tok, ids: TokenIds, head: str, bbox_ratio: float, seed: int,
             target_rule: str = "first", image_tokens: int = NUM_IMAGE_TOKENS,
             absent_ratio: float = 0.0, absent_names: str = "any") -> "SampleSet":
        rng = random.Random(seed)
        # --bbox-ratio keeps this fraction of detect samples; above 1, each object's detect
        # sample comes int(ratio) times (and once more for the fraction)
        whole, frac = (int(bbox_ratio), bbox_ratio - int(bbox_ratio)) if bbox_ratio > 1 else (0, bbox_ratio)
        items = []
        for i in range(len(targets)):
            items.append((i, "grasp"))
            items += [(i, "detect")] * (whole + (1 if rng.random() < frac else 0))
        absent = {}
        if absent_ratio > 0:
            pick = AbsentNames(targets)
            name_of = pick.lookalike if absent_names == "lookalike" else pick.name
            for i in range(len(targets)):
                if rng.random() < absent_ratio:
                    name = name_of(targets[i], rng)
                    if name is not None:
                        absent[len(items)] = name
                        items.append((i, "absent"))
        return SampleSet(targets, items, tok, ids, head, target_rule, image_tokens=image_tokens, absent=absent)

    def __len__(self) -> int:
        return len(self.items)

    def get(self, k: int) -> Sample:
        i, kind = self.items[k]
        t = self.targets[i]
        key = (str(t.image), t.roi)
        hit = self.cache.get(key)
        if hit is None:
            W = t.working()
            hit = (W, siglip_resize(W))
            if len(self.cache) < self.cache_limit:
                self.cache[key] = hit
        W, small = hit
        return build_sample(t, kind, self.tok, self.ids, self.head, W, pixels_from_small(small),
                            target_rule=self.target_rule, n_img=self.image_tokens, absent=self.absent.get(k))


class AbsentNames:
    """Names of objects that are not in an image, for --absent-ratio's `detect` samples answered
    by `<eos>`: without them every prompt has an answer, so the model learns to box the object
    most like the name, and in the simulated cell it boxed a yellow cup seen from above for
    "ball" while the ball stood elsewhere. Half of the names are of a kind absent from the image
    (bare or coloured), half of a present kind in a colour none of its objects has. Needs the
    labels' kind and colour (graspd's labels.jsonl); an object's image is known by its labelled
    objects only (one hidden below the labels' visibility floor may still be there)."""

    def __init__(self, targets: list[Target]) -> None:
        self.present: dict[str, set[tuple[str, str | None]]] = {}
        for t in targets:
            if t.kind is not None:
                self.present.setdefault(str(t.image), set()).add((t.kind, t.colour))
        self.kinds = sorted({k for p in self.present.values() for k, _ in p})
        self.colours = sorted({c for p in self.present.values() for _, c in p if c is not None})

    def name(self, t: Target, rng: random.Random) -> str | None:
        here = self.present.get(str(t.image))
        if not here or not self.colours:
            return None
        kinds_here = {k for k, _ in here}
        if rng.random() < 0.5:
            missing = [k for k in self.kinds if k not in kinds_here]
            if missing:
                k = rng.choice(missing)
                return k if rng.random() < 0.5 else f"{rng.choice(self.colours)} {k}"
        k = rng.choice(sorted(kinds_here))
        colours = [c for c in self.colours if (k, c) not in here]
        return f"{rng.choice(colours)} {k}" if colours else None

    def lookalike(self, t: Target, rng: random.Random) -> str | None:
        """`--absent-names lookalike`: a kind absent from t's image that looks like t's own from
        some view (LOOKALIKES), bare or in t's colour: "ball" or "yellow ball" beside a yellow cup
        seen from above and no ball, the confusion behind the simulated cell's wrong-object
        grasps. Colours are those of present objects, so the samples teach kinds, not that an
        unfamiliar colour is absent. None when t's kind has no absent lookalike here."""
        here = self.present.get(str(t.image))
        if not here or t.kind is None:
            return None
        kinds_here = {k for k, _ in here}
        rivals = [k for k in LOOKALIKES.get(t.kind, ()) if k in self.kinds and k not in kinds_here]
        if not rivals:
            return None
        k = rng.choice(rivals)
        return f"{t.colour} {k}" if t.colour is not None and rng.random() < 0.5 else k


# Kinds whose silhouettes meet in some view of graspd's renderer: round from above (a ball, a
# cup's or a can's top, a bowl) and long and thin (marker, banana, bottle lying down). The wrong
# groundings of the closed loop were all within these groups ("ball" on cups, "bottle" on a cup).
LOOKALIKES: dict[str, tuple[str, ...]] = {
    "ball": ("cup", "bowl", "can"), "cup": ("ball", "bowl", "can", "bottle"), "bowl": ("ball", "cup"),
    "can": ("ball", "cup", "bottle"), "bottle": ("cup", "can", "marker", "banana"),
    "marker": ("banana", "bottle"), "banana": ("marker", "bottle"), "box": ("can",),
}


# The cache keeps W and its 224-px resize as bytes (0.67 MB an image, against 1.1 MB with the
# float pixels), so that a 20000-scene set fits in RAM; the float pixels are one table lookup
# of 256 values away, the very values siglip_pixels computes (a test in test_train.py checks equality).
_PIXEL_LUT = ((((np.arange(256, dtype=np.float64) * (1 / 255)).astype(np.float32))[:, None]
               - np.asarray(IMAGE_MEAN, np.float32)) / np.asarray(IMAGE_STD, np.float32)).astype(np.float32)


def pixels_from_small(small: np.ndarray) -> torch.Tensor:
    """siglip_pixels from siglip_resize's bytes: f32[3,224,224], equal to siglip_pixels(W)."""
    x = _PIXEL_LUT[small, np.arange(3)]
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))


def split_by_image(targets: list[Target], fraction: float, seed: int) -> tuple[list[Target], list[Target]]:
    """Held-out targets by image (no image in both sets), a seeded `fraction` of the images."""
    names = sorted({str(t.image) for t in targets})
    rng = random.Random(seed)
    held = set(rng.sample(names, max(1, round(len(names) * fraction)))) if fraction > 0 and len(names) > 1 else set()
    return [t for t in targets if str(t.image) not in held], [t for t in targets if str(t.image) in held]


def collate(samples: list[Sample], pad_id: int) -> dict[str, torch.Tensor]:
    """Right-padded batch. bias[b,0,q,k] = 0 where key k is visible to query q: k is a real token
    and (k < prefix_len or k <= q): PaliGemma's prefix-LM mask, the one export.py bakes in by
    default (`prefix_bidirectional`). Padded query rows see the real keys (never an empty row)."""
    T = max(len(s.ids) for s in samples)
    B = len(samples)
    ids = torch.full((B, T), pad_id, dtype=torch.long)
    labels = torch.full((B, T), IGNORE, dtype=torch.long)
    visible = torch.zeros(B, T, T, dtype=torch.bool)
    q = torch.arange(T)[:, None]
    k = torch.arange(T)[None, :]
    for b, s in enumerate(samples):
        n = len(s.ids)
        ids[b, :n] = torch.tensor(s.ids)
        labels[b, :n] = torch.tensor(s.labels)
        visible[b] = ((k < s.prefix_len) | (k <= q)) & (k < n)
    bias = torch.zeros(B, 1, T, T)
    bias.masked_fill_(~visible[:, None], torch.finfo(torch.float32).min)
    acts = [s.action for s in samples if s.action is not None]
    return {
        "ids": ids, "labels": labels, "bias": bias,
        "positions": torch.arange(1, T + 1).expand(B, T),  # 1-based, as PaliGemma (§6.2 step 5)
        "pixels": torch.stack([p for s in samples for p in s.images]),
        "actions": torch.tensor(acts, dtype=torch.float32) if acts else torch.zeros(0, 5),
        # W's patches of every sample (its first image's slots), in slot order
        "objectness": torch.tensor([v for s in samples for v in (s.objectness or [0.0] * (s.ids.count(s.ids[0]) // len(s.images)))]),
    }


def rotated_rect(x: float, y: float, w: float, h: float, theta_deg: float) -> list[tuple[float, float]]:
    """cv2.boxPoints' rectangle (§7.1): the w side along (cos θ, sin θ), y down."""
    c, s = math.cos(math.radians(theta_deg)), math.sin(math.radians(theta_deg))
    return [(x + c * dx - s * dy, y + s * dx + c * dy) for dx, dy in
            ((-w / 2, -h / 2), (w / 2, -h / 2), (w / 2, h / 2), (-w / 2, h / 2))]


def write_labels_jsonl(targets: list[Target], out: Path) -> int:
    """Targets -> graspd's dataset layout (out/images/<n>.png working images + out/labels.jsonl),
    e.g. held-out CVAT-labelled cell frames for `graspd eval`. Returns the number of labels."""
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    names: dict[tuple, str] = {}
    lines = []
    for t in targets:
        key = (str(t.image), t.roi)
        if key not in names:
            names[key] = f"{len(names):06d}"
            t.working().save(out / "images" / f"{names[key]}.png")
        k = sum(1 for x in lines if x["image"] == f"images/{names[key]}.png")
        lines.append({"id": f"{names[key]}_{k}", "image": f"images/{names[key]}.png", "object": t.object,
                      "box": [int(v) for v in t.box],  # inclusive pixel indices (graspd's layout)
                      "grasps": [[round(v, 3) for v in g] for g in t.grasps],
                      "source": str(t.image)})
    (out / "labels.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    return len(lines)


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser(description="labels (CVAT XML, Grasp-Anything, labels.jsonl) -> graspd's "
                                             "labels.jsonl layout with working images, for `graspd eval`")
    ap.add_argument("--data", required=True, help="as train.py --data")
    ap.add_argument("--images", type=Path)
    ap.add_argument("--roi", default="top_left")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    n = write_labels_jsonl(read_any(args.data, args.roi, args.images), args.out)
    print(f"{args.out}: {n} labels")


if __name__ == "__main__":
    main()
