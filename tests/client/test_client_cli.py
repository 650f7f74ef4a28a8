"""`condo client localize` and `condo client simulate` on real files (offline, with --checkpoint)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from condo.commands.client import register


@pytest.fixture(scope="module")
def cli() -> typer.Typer:
    app = typer.Typer()
    register(app)
    return app


@pytest.fixture
def sevenscenes(tmp_path, image_bgr):
    """A 7-Scenes-layout scene 'room' with one inference sequence of 4 frames."""
    root = tmp_path / "room"
    (root / "seq-01").mkdir(parents=True)
    (root / "TrainSplit.txt").write_text("sequence1\n")
    for i in range(4):
        cv2.imwrite(str(root / "seq-01" / f"frame-{i:06d}.color.png"), np.roll(image_bgr, 5 * i, axis=1))
        pose = np.eye(4)
        pose[:3, 3] = [0.1 * i, 0.0, 0.0]
        np.savetxt(root / "seq-01" / f"frame-{i:06d}.pose.txt", pose)
    return root


def test_localize_prints_json_poses(cli, checkpoints, sevenscenes):
    frame = sevenscenes / "seq-01" / "frame-000000.color.png"
    result = CliRunner().invoke(cli, ["client", "localize", str(frame), "--checkpoint", str(checkpoints[0]),
                                      "--json"])
    assert result.exit_code == 0, result.output
    [row] = json.loads(result.stdout)
    assert row["image"] == str(frame) and len(row["position"]) == 3 and len(row["quaternion_wxyz"]) == 4


def test_localize_reports_an_unreadable_image_and_exits_2(cli, checkpoints, tmp_path):
    result = CliRunner().invoke(cli, ["client", "localize", str(tmp_path / "missing.jpg"), "--checkpoint",
                                      str(checkpoints[0])])
    assert result.exit_code == 2 and "cannot read image" in result.output


def test_localize_without_scene_or_checkpoint_is_a_clear_error(cli, tmp_path):
    result = CliRunner().invoke(cli, ["client", "localize", "x.jpg", "--cache-dir", str(tmp_path)],
                                env={"CONDO_SCENE": ""})
    assert result.exit_code == 2 and "--scene is required" in result.output


def test_simulate_replays_a_scan_as_several_clients(cli, checkpoints, sevenscenes):
    result = CliRunner().invoke(cli, ["client", "simulate", str(sevenscenes), "--scan", "seq-01", "--clients", "2",
                                      "--rate", "200", "--checkpoint", str(checkpoints[0]), "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["frames"] == 8 and [c["frames"] for c in summary["per_client"]] == [4, 4]
    assert all(c["median_m"] is not None and c["errors"] == 0 for c in summary["per_client"])


def test_simulate_unknown_scan_is_a_clear_error(cli, checkpoints, sevenscenes):
    result = CliRunner().invoke(cli, ["client", "simulate", str(sevenscenes), "--scan", "seq-09",
                                      "--checkpoint", str(checkpoints[0])])
    assert result.exit_code == 2 and "seq-09" in result.output
