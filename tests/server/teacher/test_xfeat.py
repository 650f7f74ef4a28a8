"""The learned-feature teacher (issue 15): an hloc map built with XFeat localizes the smoke preset's night
scan, which breaks SIFT; images of other places and noise are still refused; results are deterministic."""

from __future__ import annotations

import cv2
import numpy as np
import torch
from test_hloc import read
from typer.testing import CliRunner

from condo.cli import app
from server.teacher import load_teacher
from server.teacher import xfeat as xfeat_features
from server.teacher.scenemap import load_map
from shared.geometry import position_error


def test_the_map_records_xfeat_so_queries_use_it(xfeat_map):
    scene_map = load_map(xfeat_map)
    assert scene_map.conf["features"]["extractor"] == "xfeat"
    assert scene_map.descriptors.shape[1] == 64 and scene_map.codebook.shape[1] == 64


def test_night_frames_are_localized_by_xfeat_and_mostly_rejected_by_sift(xfeat_map, smoke_map, smoke, night):
    learned = load_teacher("hloc", map_path=xfeat_map)
    sift = load_teacher("hloc", map_path=smoke_map)
    errors, sift_accepted = [], 0
    for frame in night:
        result = learned.label(read(frame), smoke.intrinsics, frame)
        if result.accepted:
            errors.append(position_error(result.pose, frame.pose))
        sift_accepted += sift.label(read(frame), smoke.intrinsics, frame).accepted
    assert len(errors) >= len(night) - 1, errors
    assert np.median(errors) < 0.15, errors
    assert sift_accepted <= len(night) // 2


def test_network_loads_every_upstream_tensor_but_the_unused_fine_matcher():
    state = torch.load(xfeat_features.weights_path(), map_location="cpu", weights_only=True)
    ours = xfeat_features.load_model().state_dict()
    expected = {k for k in state if not k.startswith("fine_matcher.")}
    assert set(ours) == expected
    assert all(torch.equal(ours[k], state[k]) for k in expected)


def test_keypoints_are_in_colmap_pixels_of_the_given_image(smoke, night):
    gray = cv2.cvtColor(read(night[0]), cv2.COLOR_BGR2GRAY)
    xy, desc = xfeat_features.detect_and_describe(gray, {"top_k": 300})
    assert len(xy) == 300 and desc.shape == (300, 64)
    assert np.allclose(np.linalg.norm(desc, axis=1), 1, atol=1e-5)
    assert (xy[:, 0] > 0).all() and (xy[:, 0] < 320).all() and (xy[:, 1] > 0).all() and (xy[:, 1] < 240).all()


def test_unknown_feature_name_is_a_cli_error(smoke_dir, tmp_path):
    result = CliRunner().invoke(app, ["teacher", "build-map", str(smoke_dir), "--out", str(tmp_path / "m.npz"),
                                      "--features", "orb"])
    assert result.exit_code == 2 and "unknown features" in result.output
