"""models/commission.py: the decision rule, the pre-label correction count, and the whole flow
shortened (a few frames, a few steps, a few trials) on the workshop cell."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from vcot.commission import REFUSED, REPO, correction_share, decide, read_prelabels


def r(success, wrong=0.0):
    return {"success_rate": success, "wrong_object_rate": wrong}


def test_the_new_pair_is_recommended_only_when_it_scores_better():
    ok, why = decide({"eye-in-hand": {"old": r(0.43), "new": r(0.88)}, "eye-to-hand": {"old": r(0.17), "new": r(0.8)}})
    assert ok and "eye-in-hand" in why and "eye-to-hand" in why
    # Worse in one set-up, better in the other: refused, naming the set-up that lost.
    ok, why = decide({"eye-in-hand": {"old": r(0.43), "new": r(0.88)}, "eye-to-hand": {"old": r(0.5), "new": r(0.4)}})
    assert not ok and why.startswith("eye-to-hand") and "40.0 %" in why
    # More wrong-object grasps is worse, whatever the successes.
    ok, why = decide({"eye-in-hand": {"old": r(0.43, 0.0), "new": r(0.9, 0.01)}})
    assert not ok and "wrong object" in why
    # The same everywhere is not better.
    ok, why = decide({"eye-in-hand": {"old": r(0.5), "new": r(0.5)}})
    assert not ok and "same" in why
    assert decide({}) == (False, "nothing was scored")


def test_a_prelabel_needs_correcting_when_its_box_is_missing_or_off(tmp_path):
    labels = [{"image": "images/a.png", "object": "red cup", "box": [10, 10, 50, 50]},
              {"image": "images/a.png", "object": "blue cup", "box": [200, 200, 240, 240]},
              {"image": "images/a.png", "object": "ball", "box": [60, 60, 90, 90]},
              {"image": "images/b.png", "object": "cup", "box": [0, 0, 40, 40]}]
    xml = tmp_path / "pre.xml"
    xml.write_text("""<?xml version="1.0" encoding="utf-8"?>
<annotations><version>1.1</version>
 <image id="0" name="a.png" width="416" height="416">
  <box label="cup" occluded="0" xtl="12" ytl="11" xbr="50" ybr="52"></box>
  <box label="cup" occluded="0" xtl="20" ytl="20" xbr="40" ybr="30" rotation="30.0"></box>
  <box label="ball" occluded="0" xtl="0" ytl="0" xbr="20" ybr="20"></box>
  <box label="banana" occluded="0" xtl="100" ytl="100" xbr="150" ybr="120"></box>
 </image>
 <image id="1" name="b.png" width="416" height="416"></image>
</annotations>
""")
    pre = read_prelabels(xml)
    assert pre[("a.png", "cup")] == [12.0, 11.0, 50.0, 52.0]  # the object's box, not its grasp's
    c = correction_share(labels, pre)
    # a.png: the "cup" pre-label is the red cup's, the blue cup has none, the ball's box is
    # elsewhere; b.png's cup was not found. Deleted: the ball's box and the banana.
    assert c == {"objects": 4, "corrected": 3, "deleted": 2, "share_corrected": 0.75}


@pytest.mark.skipif(not (REPO / "target/models/sees-fast-int8/manifest.json").exists()
                    or not (REPO / "target/debug/graspd-model").exists(),
                    reason="needs scripts/setup.sh's packages and the debug build")
def test_the_whole_flow_shortened_on_the_workshop_cell(tmp_path):
    """Frames, pre-labels, fine-tune, kind check, export, both pairs scored, the decision: end
    to end in a few minutes. Whatever the (noisy) scores, the command recommends the new pair
    exactly when the rule says it is better, and exits 3 otherwise."""
    out = tmp_path / "commission"
    cmd = [sys.executable, str(REPO / "models/commission.py"), "--cell", str(REPO / "firmware_config/cell-workshop.toml"),
           "--frames", "4", "--steps", "3", "--batch", "4", "--kind-epochs", "1", "--trials", "2",
           "--setups", "eye-in-hand", "--threads", "1", "--graspd", str(REPO / "target/debug/graspd"), "--out", str(out)]
    p = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=1200)
    assert (out / "report.json").exists(), p.stdout + p.stderr
    rep = json.loads((out / "report.json").read_text())
    assert [t["name"] for t in rep["timings"]] == [
        "frames", "prelabel", "finetune", "kindcheck-crops", "kindcheck-train", "export", "kindcheck-export",
        "score-eye-in-hand-old", "score-eye-in-hand-new"], p.stdout + p.stderr
    assert all(t["seconds"] > 0 and t["peak_gib"] > 0 for t in rep["timings"])
    assert rep["prelabel"]["objects"] > 0
    s = rep["scores"]["eye-in-hand"]
    assert s["old"]["trials"] == 2 and s["new"]["trials"] == 2
    assert (rep["recommended"], rep["reason"]) == decide(rep["scores"])
    assert p.returncode == (0 if rep["recommended"] else REFUSED), p.stdout + p.stderr
    assert ("recommended (" in p.stdout) == rep["recommended"] and ("NOT recommended" in p.stdout) != rep["recommended"]
    if rep["recommended"]:
        assert f'package = "{out / "package-int8"}"' in p.stdout
    assert (out / "package-int8/manifest.json").exists() and (out / "kind-check/manifest.json").exists()
