"""`condo bench condo` on two scenes with posetransformer (paper Table 2): Train-only learns the first scene,
the second arrives later as a new scene with its own head; the table shows the new scene before and after
its inference scans and the first scene after the last round.

The two-scene dataset is the smoke preset's scans (scene ``block``) beside a mirrored copy of them 100 m
away (scene ``annex``): real PNG frames in the condo layout, a second scene at test size. The ground-truth
teacher and 20 iterations of batch 8 keep it cheap; the numbers are not measurements, the schedule and table are.
"""

import json
import shutil

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from condo.cli import app


def _two_scenes(smoke, out):
    meta = json.loads((smoke / "condo.json").read_text())
    scans = []
    for scene, shift in (("block", 0.0), ("annex", 100.0)):
        for scan in meta["scans"]:
            dst = out / scene / scan["path"]
            dst.mkdir(parents=True)
            for png in sorted((smoke / scan["path"]).glob("*.color.png")):
                pose = np.loadtxt(png.with_name(png.name.replace(".color.png", ".pose.txt")))
                if shift:
                    cv2.imwrite(str(dst / png.name), cv2.flip(cv2.imread(str(png)), 1))
                    pose[0, 3] += shift
                else:
                    shutil.copy(png, dst / png.name)
                np.savetxt(dst / png.name.replace(".color.png", ".pose.txt"), pose)
            scans.append({**scan, "name": f"{scene}/{scan['name']}", "scene": scene, "path": f"{scene}/{scan['path']}"})
    scenes = {s: {**meta["scenes"]["smoke"], "root": s} for s in ("block", "annex")}
    (out / "condo.json").write_text(json.dumps({**meta, "scenes": scenes, "scans": scans}))
    return out


@pytest.fixture(scope="module")
def new_scene_run(smoke_dataset, tmp_path_factory):
    data = _two_scenes(smoke_dataset, tmp_path_factory.mktemp("two-scenes") / "two-scenes")
    work = tmp_path_factory.mktemp("bench")
    args = ["bench", "condo", "--data", str(data), "--arch", "posetransformer", "--teacher", "gt",
            "--max-iters", "20", "--batch-size", "8", "--work", str(work)]
    result = CliRunner().invoke(app, [*args, "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout), args


def test_the_new_scene_comes_after_the_first_scene_s_scans_then_its_own(new_scene_run, smoke_dataset):
    result, _ = new_scene_run
    meta = json.loads((smoke_dataset / "condo.json").read_text())
    inference = [scan["name"] for scan in meta["scans"] if scan["role"] == "inference"]
    assert [r["scan"] for r in result["rounds"]] == [None, *(f"block/{n}" for n in inference), "scene annex",
                                                     *(f"annex/{n}" for n in inference)]
    scene_step = result["rounds"][1 + len(inference)]
    assert scene_step["num_new"] == scene_step["num_labels"] > 0  # N = the new scene's labelled frames


def test_the_table_has_each_scene_before_and_after_and_the_first_not_forgotten(new_scene_run):
    result, _ = new_scene_run
    block, annex = result["scenes"]["block"], result["scenes"]["annex"]
    assert not block["new"] and annex["new"]
    assert annex["train_only"] is None  # Train-only has no head for a scene it never saw
    for row, keys in ((block, ("train_only", "condo", "retrain_gt")), (annex, ("before", "condo", "retrain_gt"))):
        for k in keys:
            assert set(row[k]) == {"train", "inference"} and row[k]["inference"]["median_m"] >= 0
    assert "before" not in block
    # Train-only's pooled numbers are the first scene's: the only one it knows
    assert result["train_only"] == block["train_only"]


def test_the_console_shows_the_per_scene_table(new_scene_run):
    _, args = new_scene_run
    shown = CliRunner().invoke(app, args)  # read from the cache
    assert shown.exit_code == 0, shown.output
    assert "per scene" in shown.output and "annex (new)" in shown.output
