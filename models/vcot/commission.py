"""Commissioning a cell: from the cell's labelled frames to a model and a kind check that know
it, scored against the deployed pair with the daemon's own decision rule, and recommended only
when they do better.

One command runs the steps, each as the tool a person would run by hand (graspd, train.py,
train_kind_check.py, export.py), timed, with its peak resident memory:

  1. frames   the cell's labelled frames: a simulated cell's (`graspd sim dataset --config CELL`,
              whose true labels stand for the operator's corrected ones), or a real cell's CVAT
              1.1 export (`--labels`, the frames `graspd record` wrote, corrected in CVAT);
  2. prelabel the deployed package labels the same frames, asked for each kind of the cell
              (`graspd prelabel`); against the corrected labels this gives the share of objects
              an operator had to correct;
  3. finetune train.py from the deployed checkpoint (head, preset and mask read from it), on the
              cell's labels, optionally with simulated scenes mixed back in (`--mix`);
  4. kindcheck the kind check from the same labels, starting from the deployed one's weights (the
              cell's object names are its kinds and colours; `--mix` keeps the simulated ones);
  5. export   the int8 package (every Linear but Gemma2's down_proj, as the shipped one) and the
              kind-check package;
  6. score    old and new pairs closed loop in the cell (`graspd sim trial`, the daemon's
              pipeline with the kind check on, the same refusals), on held-out seeds, in each
              set-up asked for;
  7. decide   the new pair is recommended only if in every set-up it succeeds at least as often
              and grasps a wrong object no more often, and does strictly better in one; the
              config lines to deploy it are printed then, and the command exits 0. Otherwise it
              names the set-up where the new pair lost, and exits 3.

Everything lands in `--out` (report.json has every figure).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .grounding import iou
from .kind_check import kind_and_colour

REPO = Path(__file__).resolve().parents[2]
PY = sys.executable
REFUSED = 3  # exit code: the new pair is not better


@dataclass
class Step:
    name: str
    seconds: float
    peak_gib: float
    command: list[str]


@dataclass
class Report:
    cell: str
    frames: int
    steps: int
    mix: list[str]
    timings: list[Step] = field(default_factory=list)
    prelabel: dict | None = None
    scores: dict = field(default_factory=dict)  # setup -> {"old": {...}, "new": {...}}
    recommended: bool = False
    reason: str = ""
    deploy: str = ""


def run_step(report: Report, name: str, cmd: list[str], log: Path, env: dict | None = None,
             stdout: Path | None = None) -> None:
    """Runs one step as its own process; records its wall time and peak resident set (the
    process's and its children's, from wait4). Its output goes to `log` (stdout to `stdout`
    where given). A failing step stops the command with its log."""
    t0 = time.perf_counter()
    with open(log, "w") as f, open(stdout or os.devnull, "w") as out:
        p = subprocess.Popen(cmd, stdout=out if stdout else f, stderr=f, env={**os.environ, **(env or {})})
        _, status, usage = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    seconds = time.perf_counter() - t0
    report.timings.append(Step(name, round(seconds, 1), round(usage.ru_maxrss / 1024 ** 2, 2), [str(c) for c in cmd]))
    print(f"[{name}] {seconds:.1f} s, peak {usage.ru_maxrss / 1024 ** 2:.2f} GiB", flush=True)
    if p.returncode != 0:
        report.reason = f"step {name} failed (exit {p.returncode}), see {log}"
        (log.parent / "report.json").write_text(json.dumps(asdict(report), indent=1) + "\n")
        tail = log.read_text().strip().splitlines()[-5:]
        raise SystemExit(f"commission: step {name} failed (exit {p.returncode}); {log}:\n  " + "\n  ".join(tail))


def graspd_binary(given: Path | None) -> Path:
    """The graspd to run (its sibling graspd-model runs the model commands): the release build
    where there is one, else the debug build."""
    if given is not None:
        return given
    for b in ("release", "debug"):
        p = REPO / "target" / b / "graspd"
        if p.exists() and (p.parent / "graspd-model").exists():
            return p
    raise SystemExit("commission: no target/{release,debug}/graspd with graspd-model beside it; run cargo build")


def correction_share(labels: list[dict], prelabels: dict[tuple[str, str], list[float]]) -> dict:
    """How many of the corrected labels' objects the pre-labels got wrong. Pre-labels are asked
    by kind (the cell's vocabulary, "cup", "box", ...): an object needs correcting when its
    frame has no pre-label of its kind within IoU 0.5 of its box (the operator draws or moves the
    box, and its grasp with it); a pre-label that matches no object of its kind in its frame is
    deleted. `prelabels`: (frame file name, kind) -> box, in the labels' pixels."""
    objects: dict[tuple[str, str], list[list[float]]] = {}
    for r in labels:
        objects.setdefault((Path(r["image"]).name, kind_and_colour(r["object"])[0]), []).append(r["box"])
    n = sum(len(v) for v in objects.values())
    wrong = extra = 0
    for key, boxes in objects.items():
        pre = prelabels.get(key)
        hit = pre is not None and any(iou(pre, b) >= 0.5 for b in boxes)
        wrong += len(boxes) - (1 if hit else 0)
    extra = sum(1 for key, pre in prelabels.items()
                if not any(iou(pre, b) >= 0.5 for b in objects.get(key, [])))
    return {"objects": n, "corrected": wrong, "deleted": extra, "share_corrected": round(wrong / max(1, n), 4)}


def read_prelabels(xml: Path) -> dict[tuple[str, str], list[float]]:
    """The boxes of `graspd prelabel`'s CVAT 1.1 XML: (image name, label) -> [x1, y1, x2, y2]."""
    import xml.etree.ElementTree as ET

    out = {}
    for image in ET.parse(xml).getroot().iter("image"):
        for b in image.iter("box"):
            if b.get("rotation") not in (None, "0", "0.0", "0.00"):
                continue  # a grasp, drawn as a rotated box with the object's label
            if any(a.get("name") == "grasp_label" for a in b.iter("attribute")):
                continue
            key = (Path(image.get("name")).name, b.get("label"))
            out.setdefault(key, [float(b.get(k)) for k in ("xtl", "ytl", "xbr", "ybr")])
    return out


def decide(scores: dict) -> tuple[bool, str]:
    """The rule: better in no set-up, or worse in one (fewer successes or more wrong-object
    grasps), and the new pair is not recommended. `scores`: setup -> {"old": r, "new": r}, each r
    a `graspd sim trial --json` report (success_rate, wrong_object_rate)."""
    if not scores:
        return False, "nothing was scored"
    better = []
    for setup, s in scores.items():
        o, n = s["old"], s["new"]
        if n["success_rate"] < o["success_rate"]:
            return False, (f"{setup}: the new pair succeeds in {100 * n['success_rate']:.1f} % against the deployed "
                           f"pair's {100 * o['success_rate']:.1f} %")
        if n["wrong_object_rate"] > o["wrong_object_rate"]:
            return False, (f"{setup}: the new pair grasps a wrong object in {100 * n['wrong_object_rate']:.1f} % "
                           f"against the deployed pair's {100 * o['wrong_object_rate']:.1f} %")
        if n["success_rate"] > o["success_rate"]:
            better.append(setup)
    if not better:
        return False, "the new pair scores the same as the deployed one in every set-up"
    return True, "better in " + ", ".join(better) + " and no worse anywhere"


def trial(graspd: Path, cell: Path, setup: str, model: Path, kind_check: Path, trials: int, seed: int,
          lift_check: float | None, out: Path) -> list[str]:
    cmd = [str(graspd), "sim", "trial", "--config", str(cell), "--model", str(model), "--kind-check", str(kind_check),
           "--trials", str(trials), "--seed", str(seed), "--setup", setup, "--json", "--out", str(out)]
    if lift_check is not None and setup == "eye-to-hand":
        cmd += ["--lift-check", str(lift_check)]
    return cmd


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cell", type=Path, required=True, help="the cell's graspd config (a simulated cell: its [sim] style)")
    ap.add_argument("--deployed-checkpoint", type=Path, default=REPO / "models/trained/sees-fast",
                    help="the checkpoint of the deployed package (fine-tuning starts from it)")
    ap.add_argument("--deployed-package", type=Path, default=REPO / "target/models/sees-fast-int8")
    ap.add_argument("--deployed-kind-check", type=Path, default=REPO / "target/models/kind-check")
    ap.add_argument("--deployed-kind-weights", type=Path, default=REPO / "models/trained/kind-check",
                    help="the deployed kind check's weights (its training starts from them)")
    ap.add_argument("--frames", type=int, default=200, help="labelled frames of the cell to commission with")
    ap.add_argument("--frames-seed", type=int, default=101)
    ap.add_argument("--steps", type=int, default=600, help="fine-tuning steps")
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--mix", type=Path, action="append", default=[],
                    help="a graspd sim dataset of the old cell mixed into both trainings (keeps what they knew)")
    ap.add_argument("--kind-epochs", type=int, default=8)
    ap.add_argument("--kind-lr", type=float, default=1e-3)
    ap.add_argument("--setups", default="eye-in-hand,eye-to-hand")
    ap.add_argument("--trials", type=int, default=300, help="closed-loop commands per set-up and pair")
    ap.add_argument("--trial-seed", type=int, default=9001, help="held out: trials draw their own scenes")
    ap.add_argument("--lift-check", type=float, default=0.05, help="eye-to-hand trials' lift check (m; 0: off)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--graspd", type=Path, help="the graspd binary (default: target/release, else target/debug)")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)

    g = graspd_binary(args.graspd)
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    cell = args.cell.resolve()
    rep = Report(cell=str(cell), frames=args.frames, steps=args.steps, mix=[str(m) for m in args.mix])
    threads = {"OMP_NUM_THREADS": str(args.threads)}

    # 1. The cell's labelled frames (working images + labels.jsonl).
    frames = out / "frames"
    run_step(rep, "frames", [str(g), "sim", "dataset", "--config", str(cell), "--split", "seen",
                             "--scenes", str(args.frames), "--seed", str(args.frames_seed), "--jobs", str(args.threads),
                             "--out", str(frames)], out / "frames.log")
    labels = [json.loads(line) for line in (frames / "labels.jsonl").read_text().splitlines() if line.strip()]
    kinds = sorted({kind_and_colour(r["object"])[0] for r in labels})

    # 2. Pre-labels from the deployed package, against the corrected labels.
    pre = out / "prelabels.xml"
    run_step(rep, "prelabel", [str(g), "prelabel", "--model", str(args.deployed_package), "--frames",
                               str(frames / "images"), "--objects", ",".join(kinds), "--config", str(cell),
                               "--out", str(pre)], out / "prelabel.log", threads)
    rep.prelabel = correction_share(labels, read_prelabels(pre))
    print(f"[prelabel] {rep.prelabel['corrected']} of {rep.prelabel['objects']} objects needed correcting "
          f"({100 * rep.prelabel['share_corrected']:.1f} %), {rep.prelabel['deleted']} pre-labels deleted", flush=True)

    # 3. Fine-tune from the deployed checkpoint.
    ckpt = out / "checkpoint"
    data = ["--data", str(frames)] + [a for m in args.mix for a in ("--data", str(m))]
    run_step(rep, "finetune", [PY, str(REPO / "models/train.py"), "--init", str(args.deployed_checkpoint), *data,
                               "--out", str(ckpt), "--train", "all", "--steps", str(args.steps),
                               "--batch", str(args.batch), "--lr", str(args.lr), "--warmup-steps",
                               str(max(1, args.steps // 12)), "--threads", str(args.threads), "--batch-by-kind",
                               "--bbox-ratio", "1", "--grasp-target", "central", "--loc-sigma", "8",
                               "--aux-objectness", "1.0", "--eval-every", str(args.steps), "--val-fraction", "0.05",
                               "--seed", "1", "--no-progress"], out / "finetune.log", threads)

    # 4. The kind check from the same labels (and the old cell's, with --mix).
    kc_data = ["--dataset", str(frames)] + [a for m in args.mix for a in ("--dataset", str(m))]
    run_step(rep, "kindcheck-crops", [PY, str(REPO / "models/train_kind_check.py"), "extract", *kc_data,
                                      "--out", str(out / "kind-crops.pt"), "--jobs", str(args.threads)],
             out / "kindcheck-crops.log", threads)
    run_step(rep, "kindcheck-train", [PY, str(REPO / "models/train_kind_check.py"), "train", "--cache",
                                      str(out / "kind-crops.pt"), "--out", str(out / "kind-weights"), "--epochs",
                                      str(args.kind_epochs), "--lr", str(args.kind_lr), "--init",
                                      str(args.deployed_kind_weights), "--threads", str(args.threads)],
             out / "kindcheck-train.log", threads)

    # 5. Export both.
    pkg, kc = out / "package-int8", out / "kind-check"
    first = labels[0]
    run_step(rep, "export", [PY, str(REPO / "models/export.py"), "--checkpoint", str(ckpt), "--out", str(pkg),
                             "--quantize", "int8", "--keep-float", "down_proj", "--verify-image",
                             str(frames / first["image"]), "--verify-object", first["object"],
                             "--threads", str(args.threads)], out / "export.log", threads)
    run_step(rep, "kindcheck-export", [PY, str(REPO / "models/train_kind_check.py"), "export", "--weights",
                                       str(out / "kind-weights"), "--out", str(kc)], out / "kindcheck-export.log")

    # 6. Old and new, closed loop, held-out seeds, the kind check on.
    lift = args.lift_check if args.lift_check > 0 else None
    for setup in [s.strip() for s in args.setups.split(",") if s.strip()]:
        rep.scores[setup] = {}
        for who, model, kind in (("old", args.deployed_package, args.deployed_kind_check), ("new", pkg, kc)):
            report = out / f"score-{setup}-{who}.json"  # `graspd sim trial --json`'s report
            run_step(rep, f"score-{setup}-{who}", trial(g, cell, setup, model, kind, args.trials, args.trial_seed,
                                                         lift, out / f"trials-{setup}-{who}"),
                     out / f"score-{setup}-{who}.log", threads, stdout=report)
            rep.scores[setup][who] = {k: v for k, v in json.loads(report.read_text()).items() if k != "results"}

    # 7. Decide.
    rep.recommended, rep.reason = decide(rep.scores)
    print()
    print(f"{'set-up':<12} {'pair':<4} {'success':>8} {'wrong':>6} {'refused':>8} {'kind-refused':>13}")
    for setup, s in rep.scores.items():
        for who in ("old", "new"):
            r = s[who]
            print(f"{setup:<12} {who:<4} {100 * r['success_rate']:>7.1f}% {100 * r['wrong_object_rate']:>5.1f}% "
                  f"{r['refused']:>8} {r['kind_refused']:>13}")
    total = sum(t.seconds for t in rep.timings if not t.name.startswith("score"))
    print(f"commissioning (frames to packages, scoring apart): {total:.0f} s; "
          f"peak {max(t.peak_gib for t in rep.timings):.2f} GiB")
    if rep.recommended:
        rep.deploy = f'[model]\npackage = "{pkg}"\nkind_check = "{kc}"\n'
        print(f"recommended ({rep.reason}). To deploy, in {cell.name}:\n\n{rep.deploy}")
    else:
        print(f"NOT recommended: {rep.reason}. Keep the deployed package.")
    (out / "report.json").write_text(json.dumps(asdict(rep), indent=1) + "\n")
    if not rep.recommended:
        raise SystemExit(REFUSED)


if __name__ == "__main__":
    main()
