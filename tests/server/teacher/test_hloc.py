"""The hloc teacher end to end on the smoke preset: accurate on clean held-out frames, refuses what it
cannot localize (with a reason, never a pose), deterministic, and its map file is versioned and exportable."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pycolmap
import pytest
from typer.testing import CliRunner

from condo.cli import app
from server.data.synth.conditions import make as make_conditions
from server.data.synth.pipeline import build_world, render_frame
from server.data.synth.presets import INTRINSICS as SYNTH_INTRINSICS
from server.data.synth.presets import PRESETS
from server.data.synth.trajectory import poses as trajectory_poses
from server.data.synth.world import scene_rng
from server.teacher import load_teacher
from server.teacher.scenemap import MapError, export_colmap, load_map, save_map
from shared.geometry import position_error, project, rotation_error_deg


def read(frame) -> np.ndarray:
    image = cv2.imread(str(frame.image_path), cv2.IMREAD_COLOR)
    assert image is not None
    return image


@pytest.fixture(scope="module")
def hloc(smoke_map):
    return load_teacher("hloc", map_path=smoke_map)


def test_clean_heldout_frames_are_localized_accurately(hloc, smoke, heldout_frames):
    for frame in heldout_frames[::4]:
        result = hloc.label(read(frame), smoke.intrinsics, frame)
        assert result.accepted and result.reason is None, result
        assert position_error(result.pose, frame.pose) < 0.10  # 0.3 % of the 34 m scene
        assert rotation_error_deg(result.pose, frame.pose) < 0.5
        assert result.inliers >= 50 and 0.5 < result.inlier_ratio <= 1.0 and result.ms > 0


def test_query_at_another_resolution_is_scaled(hloc, smoke, heldout_frames):
    frame = heldout_frames[2]
    big = cv2.resize(read(frame), (640, 480), interpolation=cv2.INTER_CUBIC)
    # Intrinsics of the 320x240 camera: the teacher scales them to the image it is given.
    result = hloc.label(big, smoke.intrinsics, frame)
    assert result.accepted
    assert position_error(result.pose, frame.pose) < 0.15 and rotation_error_deg(result.pose, frame.pose) < 0.7


def _room_image():
    spec = PRESETS["pose-change"]["scenes"]["room"]
    room = build_world("room", spec, seed=0)
    c2w = trajectory_poses(room, 8, scene_rng(0, "room", 3, 0), {})[3]
    return render_frame(room, make_conditions(weather="overcast"), c2w, SYNTH_INTRINSICS, 0, 0, 3)


def _other_block_image():
    spec = PRESETS["smoke"]["scenes"]["smoke"]
    block = build_world("smoke", spec, seed=7)  # same kind of scene, another city block
    c2w = trajectory_poses(block, 8, scene_rng(7, "smoke", 3, 0), {})[5]
    return render_frame(block, make_conditions(weather="sunny"), c2w, SYNTH_INTRINSICS, 7, 0, 5)


@pytest.mark.parametrize("make_image", [
    lambda: np.random.default_rng(0).integers(0, 256, (240, 320, 3), dtype=np.uint8),
    lambda: np.zeros((240, 320, 3), np.uint8),
    _room_image,
    _other_block_image,
], ids=["random-noise", "all-black", "indoor-room", "other-city-block"])
def test_images_it_cannot_localize_are_rejected_with_a_reason(hloc, smoke, make_image):
    result = hloc.label(make_image(), smoke.intrinsics)
    assert not result.accepted and result.pose is None
    assert result.reason in {"too_few_features", "no_retrieval_match", "too_few_matches", "pnp_failed",
                             "too_few_inliers", "low_inlier_ratio"}


def test_all_black_image_is_rejected_for_lack_of_features(hloc, smoke):
    assert hloc.label(np.zeros((240, 320, 3), np.uint8), smoke.intrinsics).reason == "too_few_features"


def test_results_are_deterministic(smoke_map, smoke):
    frame = smoke.by_role("inference")[0].frames[10]
    image = read(frame)
    first = load_teacher("hloc", map_path=smoke_map).label(image, smoke.intrinsics)
    second = load_teacher("hloc", map_path=smoke_map).label(image, smoke.intrinsics)
    assert first.accepted and second.accepted
    assert np.array_equal(first.pose.to_vector(), second.pose.to_vector())
    assert (first.inliers, first.inlier_ratio) == (second.inliers, second.inlier_ratio)


def test_retrieval_teacher_returns_a_map_image_pose(smoke_map, smoke, heldout_frames):
    teacher = load_teacher("retrieval", map_path=smoke_map)
    scene_map = load_map(smoke_map)
    frame = heldout_frames[5]
    result = teacher.label(read(frame), smoke.intrinsics, frame)
    assert result.accepted
    assert any(np.array_equal(result.pose.to_vector(), p.to_vector()) for p in scene_map.poses)
    assert position_error(result.pose, frame.pose) < 3.0
    assert teacher.label(np.zeros((240, 320, 3), np.uint8), smoke.intrinsics).reason == "too_few_features"


def test_map_file_round_trips_and_refuses_other_versions(smoke_map, tmp_path):
    scene_map = load_map(smoke_map)
    assert scene_map.scene == "smoke" and len(scene_map.points3d) > 1000
    copy = load_map(save_map(scene_map, tmp_path / "copy.npz"))
    assert np.array_equal(copy.points3d, scene_map.points3d) and copy.names == scene_map.names
    with np.load(smoke_map, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(str(arrays["header"]))
    arrays["header"] = np.array(json.dumps({**header, "version": 999}))
    np.savez(tmp_path / "future.npz", **arrays)
    with pytest.raises(MapError, match="version 999"):
        load_map(tmp_path / "future.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a map")
    with pytest.raises(MapError):
        load_map(tmp_path / "junk.npz")


def test_colmap_export_is_read_by_pycolmap(smoke_map, tmp_path):
    scene_map = load_map(smoke_map)
    reconstruction = pycolmap.Reconstruction(str(export_colmap(scene_map, tmp_path / "model")))
    assert reconstruction.num_images() == scene_map.num_images
    assert reconstruction.num_points3D() == len(scene_map.points3d)
    image = reconstruction.images[1]
    centre = image.cam_from_world().inverse().translation
    assert np.allclose(centre, scene_map.poses[0].t, atol=1e-9)


def test_map_points_reproject_onto_their_keypoints(smoke_map):
    scene_map = load_map(smoke_map)
    K = scene_map.intrinsics.K()
    for i in range(0, scene_map.num_images, 10):
        rows = scene_map.image_rows(i)
        uv, depth = project(scene_map.poses[i], K, scene_map.points3d[scene_map.point_ids[rows]])
        residual = np.linalg.norm(uv - scene_map.keypoints[rows], axis=1)
        assert np.all(depth > 0) and np.median(residual) < 0.5 and np.max(residual) < 3.0


def test_cli_eval_json_has_the_documented_keys(smoke_map, smoke_dir):
    result = CliRunner().invoke(app, ["teacher", "eval", str(smoke_map), str(smoke_dir), "--teacher", "hloc",
                                      "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    for key in ("accepted_rate", "wrong_accepted_rate", "median_m", "median_deg", "mean_m", "mean_deg",
                "ms_per_query"):
        assert key in summary
    # the day scan as before; the night scan (issue 15) is the one SIFT cannot label: test_xfeat.py
    day = summary["per_scan"]["seq-03"]
    assert day["accepted_rate"] >= 0.9 and day["wrong_accepted_rate"] <= 0.02
    assert summary["wrong_accepted_rate"] <= 0.02


@pytest.mark.parametrize("args, message", [
    (["teacher", "eval", "MISSING.npz", ".", "--json"], "no such map"),
    (["teacher", "eval", "MAP", ".", "--teacher", "oracle"], "unknown teacher"),
    (["teacher", "build-map", "/nonexistent/data", "--out", "x.npz"], "not a directory"),
])
def test_cli_bad_input_exits_2_with_a_message(args, message, smoke_map):
    args = [str(smoke_map) if a == "MAP" else a for a in args]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2
    assert message in result.output


def test_queries_take_the_maps_query_features_and_older_maps_keep_512(smoke_map, smoke):
    from server.teacher import hloc as hloc_pipeline

    scene_map = load_map(smoke_map)
    assert scene_map.conf["query_features"] == {"max_keypoints": 512}
    image = read(smoke.by_role("inference")[0].frames[10])

    def keypoints(conf=None) -> int:
        return hloc_pipeline.query(scene_map, image, smoke.intrinsics, conf).evidence.num_keypoints

    default = keypoints()
    assert 250 < default <= 512
    scene_map.conf = {k: v for k, v in scene_map.conf.items() if k != "query_features"}  # a map from before
    assert keypoints() == default
    scene_map.conf["query_features"] = {"max_keypoints": 200}
    assert keypoints() == 200
    assert keypoints({"features": {"max_keypoints": 250}}) == 250  # the query conf overrides the map
