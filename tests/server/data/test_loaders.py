"""Each real-dataset loader, on a tiny fixture written in that dataset's own format.

Fixture poses are written with scipy or pycolmap directly (not with the adapters under test), so the tests
check the conventions, not only that the code agrees with itself.
"""

import logging
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from server.data.loaders.cambridge import load_cambridge
from server.data.loaders.colmap import load_colmap
from server.data.loaders.fourseasons import load_fourseasons
from server.data.loaders.sevenscenes import load_sevenscenes
from server.data.scans import DatasetError, detect_format, load_dataset
from shared.geometry import position_error, rotation_error_deg


def cam_to_world_matrices(n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for R in Rotation.random(n, random_state=seed).as_matrix():
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, rng.uniform(-20, 20, 3)
        out.append(T)
    return out


def assert_frame_pose(frame, T_wc: np.ndarray) -> None:
    np.testing.assert_allclose(frame.pose.t, T_wc[:3, 3], atol=1e-6)
    np.testing.assert_allclose(frame.pose.R_wc, T_wc[:3, :3], atol=1e-6)


# --- 7-Scenes --------------------------------------------------------------------------------------

def write_sevenscenes(root: Path, poses: dict[str, list[np.ndarray]], train: list[int], test: list[int]):
    for seq, Ts in poses.items():
        (root / seq).mkdir(parents=True)
        for i, T in enumerate(Ts):
            np.savetxt(root / seq / f"frame-{i:06d}.pose.txt", T)
    (root / "TrainSplit.txt").write_text("".join(f"sequence{i}\n" for i in train))
    (root / "TestSplit.txt").write_text("".join(f"sequence{i}\n" for i in test))


def test_sevenscenes_reads_camera_to_world_and_split_roles(tmp_path):
    poses = {"seq-01": cam_to_world_matrices(3, 0), "seq-02": cam_to_world_matrices(2, 1)}
    write_sevenscenes(tmp_path / "chess", poses, train=[1], test=[2])
    ds = load_dataset(tmp_path / "chess", sevenscenes_focal=585.0)
    assert [(s.name, s.role, len(s.frames)) for s in ds.scans] == [("seq-01", "train", 3),
                                                                    ("seq-02", "inference", 2)]
    assert ds.intrinsics.fx == 585.0 and ds.scans[0].scene == "chess"
    assert ds.scans[1].frames[1].image_path == tmp_path / "chess/seq-02/frame-000001.color.png"
    assert_frame_pose(ds.scans[1].frames[1], poses["seq-02"][1])


def test_sevenscenes_rejects_a_bad_split_line(tmp_path):
    write_sevenscenes(tmp_path, {"seq-01": cam_to_world_matrices(1, 0)}, train=[1], test=[])
    (tmp_path / "TrainSplit.txt").write_text("seq1\n")
    with pytest.raises(DatasetError, match="sequenceN"):
        load_sevenscenes(tmp_path)


# --- Cambridge Landmarks ---------------------------------------------------------------------------

CAMBRIDGE_HEADER = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"


def cambridge_line(name: str, T_wc: np.ndarray) -> str:
    # WPQR: the world-to-camera rotation, wxyz.
    x, y, z, w = Rotation.from_matrix(T_wc[:3, :3].T).as_quat()
    return f"{name} {' '.join(f'{v:.12f}' for v in (*T_wc[:3, 3], w, x, y, z))}\n"


@pytest.fixture
def cambridge_scene(tmp_path) -> tuple[Path, list[np.ndarray]]:
    root = tmp_path / "KingsCollege"
    root.mkdir()
    Ts = cam_to_world_matrices(5, 2)
    # seq2 listed out of order to check frames are sorted; one corrupt line like GreatCourt's.
    train = (cambridge_line("seq1/frame00001.png", Ts[0]) + cambridge_line("seq2/frame00002.png", Ts[2])
             + "seq2/frame00009.png 3114946576.0 -1.0 2.0 0.5 0.5 0.5 0.5\n"
             + cambridge_line("seq2/frame00001.png", Ts[1]))
    test = cambridge_line("seq3/frame00001.png", Ts[3]) + cambridge_line("seq3/frame00002.png", Ts[4])
    (root / "dataset_train.txt").write_text(CAMBRIDGE_HEADER + train)
    (root / "dataset_test.txt").write_text(CAMBRIDGE_HEADER + test + "\n")
    return root, Ts


def test_cambridge_maps_sequences_to_scans_and_files_to_roles(cambridge_scene):
    root, _ = cambridge_scene
    ds = load_cambridge(root)
    assert [(s.name, s.role, len(s.frames)) for s in ds.scans] == [
        ("seq1", "train", 1), ("seq2", "train", 2), ("seq3", "inference", 2)]
    assert ds.scenes == ["KingsCollege"]
    assert [f.image_path.name for f in ds.scan("seq2").frames] == ["frame00001.png", "frame00002.png"]
    assert ds.scan("seq2").frames[0].image_path == root / "seq2/frame00001.png"


def test_cambridge_reads_centre_and_world_to_camera_wpqr(cambridge_scene):
    root, Ts = cambridge_scene
    ds = load_cambridge(root)
    assert_frame_pose(ds.scan("seq2").frames[0], Ts[1])
    assert_frame_pose(ds.scan("seq3").frames[1], Ts[4])


def test_cambridge_skips_absurd_translation_with_a_warning(cambridge_scene, caplog):
    root, _ = cambridge_scene
    with caplog.at_level(logging.WARNING, logger="server.data.loaders.cambridge"):
        ds = load_cambridge(root)
    assert "frame00009.png" not in {f.image_path.name for f in ds.scan("seq2").frames}
    assert any("frame00009.png" in r.getMessage() for r in caplog.records)
    assert ds.scene_extent_m["KingsCollege"] < 100


def test_cambridge_rejects_a_malformed_line_with_its_number(cambridge_scene):
    root, _ = cambridge_scene
    (root / "dataset_test.txt").write_text(CAMBRIDGE_HEADER + "seq3/frame00001.png 1 2 3\n")
    with pytest.raises(DatasetError, match="dataset_test.txt:4"):
        load_cambridge(root)


def test_cambridge_is_detected_by_load_dataset(cambridge_scene):
    root, _ = cambridge_scene
    assert detect_format(root) == "cambridge"
    assert len(load_dataset(root).by_role("inference")) == 1


# --- COLMAP ----------------------------------------------------------------------------------------

def colmap_reconstruction(names: list[str], Ts: list[np.ndarray]) -> pycolmap.Reconstruction:
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=320, height=240,
                                                    params=[300.0, 310.0, 160.0, 120.0], camera_id=1))
    for image_id, (name, T_wc) in enumerate(zip(names, Ts, strict=True), start=1):
        cam_from_world = pycolmap.Rigid3d(np.linalg.inv(T_wc)[:3])
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=image_id),
                                         cam_from_world)
    return rec


NAMES = ["seqB/0002.png", "seqA/0001.png", "seqA/0000.png", "seqB/0001.png"]


@pytest.mark.parametrize("kind", ["text", "binary"])
def test_colmap_model_poses_and_intrinsics_round_trip(tmp_path, kind):
    Ts = cam_to_world_matrices(len(NAMES), 3)
    model = tmp_path / "scene" / "sparse" / "0"
    model.mkdir(parents=True)
    rec = colmap_reconstruction(NAMES, Ts)
    rec.write_text(model) if kind == "text" else rec.write_binary(model)
    (tmp_path / "scene" / "images").mkdir()

    ds = load_colmap(tmp_path / "scene", {"inference_scans": ["seqB"]})
    assert [(s.name, s.role, len(s.frames)) for s in ds.scans] == [("seqA", "train", 2),
                                                                    ("seqB", "inference", 2)]
    assert ds.intrinsics.to_dict() == dict(width=320, height=240, fx=300.0, fy=310.0, cx=160.0, cy=120.0)
    by_name = {f"{f.scan}/{f.image_path.name}": f for s in ds.scans for f in s.frames}
    for name, T_wc, image in zip(NAMES, Ts, [rec.images[i] for i in range(1, 5)], strict=True):
        frame = by_name[name]
        assert_frame_pose(frame, T_wc)
        np.testing.assert_allclose(frame.pose.t, image.cam_from_world().tgt_origin_in_src(), atol=1e-9)
        assert frame.image_path == tmp_path / "scene" / "images" / name
    assert [f.image_path.name for f in ds.scan("seqA").frames] == ["0000.png", "0001.png"]


def test_colmap_text_and_binary_give_the_same_dataset(tmp_path):
    rec = colmap_reconstruction(NAMES, cam_to_world_matrices(len(NAMES), 4))
    for kind in ("text", "binary"):
        (tmp_path / kind).mkdir()
        rec.write_text(tmp_path / kind) if kind == "text" else rec.write_binary(tmp_path / kind)
    a, b = load_colmap(tmp_path / "text"), load_colmap(tmp_path / "binary")
    fa = [f for s in a.scans for f in s.frames]
    fb = [f for s in b.scans for f in s.frames]
    assert [f.key for f in fa] == [f.key for f in fb]
    assert max(position_error(x.pose, y.pose) for x, y in zip(fa, fb, strict=True)) < 1e-9
    assert max(rotation_error_deg(x.pose, y.pose) for x, y in zip(fa, fb, strict=True)) < 1e-5


def test_colmap_reads_a_legacy_text_model_without_rigs_and_frames(tmp_path):
    Ts = cam_to_world_matrices(2, 5)
    rec = colmap_reconstruction(["a.png", "b.png"], Ts)
    rec.write_text(tmp_path)
    (tmp_path / "rigs.txt").unlink()
    (tmp_path / "frames.txt").unlink()
    ds = load_colmap(tmp_path, {"scene": "hall"})
    assert [(s.name, len(s.frames)) for s in ds.scans] == [("hall", 2)]
    assert_frame_pose(ds.scans[0].frames[1], Ts[1])


def test_colmap_single_scan_when_not_grouping_by_folder(tmp_path):
    colmap_reconstruction(NAMES, cam_to_world_matrices(len(NAMES), 6)).write_binary(tmp_path)
    ds = load_colmap(tmp_path, {"group_by_folder": False, "scene": "s"})
    assert [(s.name, len(s.frames)) for s in ds.scans] == [("s", 4)]


def test_colmap_rejects_an_unknown_inference_scan(tmp_path):
    colmap_reconstruction(NAMES, cam_to_world_matrices(len(NAMES), 6)).write_binary(tmp_path)
    with pytest.raises(DatasetError, match="seqZ"):
        load_colmap(tmp_path, {"inference_scans": ["seqZ"]})


def test_colmap_is_detected_by_load_dataset_under_sparse_0(tmp_path):
    (tmp_path / "sparse" / "0").mkdir(parents=True)
    colmap_reconstruction(NAMES, cam_to_world_matrices(len(NAMES), 7)).write_text(tmp_path / "sparse" / "0")
    assert detect_format(tmp_path) == "colmap"
    assert len(load_dataset(tmp_path).scans) == 2


# --- 4Seasons --------------------------------------------------------------------------------------

GNSS_HEADER = "# frame_id, tx, ty, tz, qx, qy, qz, qw, scale, fusion_quality, v3\n"


def gnss_line(frame_id: int, T_wc: np.ndarray) -> str:
    qx, qy, qz, qw = Rotation.from_matrix(T_wc[:3, :3]).as_quat()  # cam0-to-world, xyzw
    values = ", ".join(f"{v:.12f}" for v in (*T_wc[:3, 3], qx, qy, qz, qw))
    return f"{frame_id}, {values}, 1.0231, 2, 0\n"


@pytest.fixture
def fourseasons_root(tmp_path) -> tuple[Path, dict[str, dict[int, np.ndarray]]]:
    root = tmp_path / "office_loop"
    (root / "calibration").mkdir(parents=True)
    (root / "calibration" / "undistorted_calib_0.txt").write_text(
        "Pinhole 501.4757919305817 501.4757919305817 421.7953735163109 167.65799492501083 0 0 0 0\n"
        "800 400\ncrop\n800 400\n")
    poses = {}
    for k, rec in enumerate(["recording_2020-03-24_17-36-22", "recording_2021-01-07_12-04-03"]):
        (root / rec).mkdir()
        Ts = cam_to_world_matrices(3, 10 + k)
        ids = [1585068216000000000 + 333_333_333 * i for i in (2, 0, 1)]  # out of order on purpose
        (root / rec / "GNSSPoses.txt").write_text(GNSS_HEADER + "".join(gnss_line(i, T) for i, T in
                                                                        zip(ids, Ts, strict=True)))
        poses[rec] = dict(zip(ids, Ts, strict=True))
    return root, poses


def test_fourseasons_reads_xyzw_camera_to_world(fourseasons_root):
    root, poses = fourseasons_root
    ds = load_fourseasons(root)
    for scan in ds.scans:
        ids = sorted(poses[scan.name])
        assert [f.image_path.name for f in scan.frames] == [f"{i}.png" for i in ids]
        for frame, frame_id in zip(scan.frames, ids, strict=True):
            assert_frame_pose(frame, poses[scan.name][frame_id])
            assert frame.image_path.parent == root / scan.name / "undistorted_images" / "cam0"


def test_fourseasons_maps_recordings_to_scans_and_reads_calibration(fourseasons_root):
    root, _ = fourseasons_root
    ds = load_fourseasons(root, {"inference_scans": ["recording_2021-01-07_12-04-03"]})
    assert [(s.name, s.role) for s in ds.scans] == [("recording_2020-03-24_17-36-22", "train"),
                                                     ("recording_2021-01-07_12-04-03", "inference")]
    assert (ds.intrinsics.width, ds.intrinsics.height) == (800, 400)
    assert ds.intrinsics.fx == pytest.approx(501.4757919305817)
    assert ds.intrinsics.cy == pytest.approx(167.65799492501083)


def test_fourseasons_single_recording_dir_uses_calibration_beside_it(fourseasons_root):
    root, poses = fourseasons_root
    ds = load_fourseasons(root / "recording_2020-03-24_17-36-22")
    assert [len(s.frames) for s in ds.scans] == [3] and ds.intrinsics.width == 800


def test_fourseasons_without_calibration_asks_for_intrinsics(fourseasons_root):
    root, _ = fourseasons_root
    (root / "calibration" / "undistorted_calib_0.txt").unlink()
    with pytest.raises(DatasetError, match="intrinsics"):
        load_fourseasons(root)
    given = dict(width=800, height=400, fx=500.0, fy=500.0, cx=400.0, cy=200.0)
    assert load_fourseasons(root, {"intrinsics": given}).intrinsics.to_dict() == given


def test_fourseasons_rejects_a_short_line(fourseasons_root):
    root, _ = fourseasons_root
    (root / "recording_2020-03-24_17-36-22" / "GNSSPoses.txt").write_text(GNSS_HEADER + "1, 2, 3\n")
    with pytest.raises(DatasetError, match="GNSSPoses.txt:2"):
        load_fourseasons(root)


def test_fourseasons_is_detected_by_load_dataset(fourseasons_root):
    root, _ = fourseasons_root
    assert detect_format(root) == "4seasons"
    assert len(load_dataset(root).scans) == 2


# --- dispatch --------------------------------------------------------------------------------------

def test_load_dataset_names_the_formats_it_knows_for_an_unknown_directory(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(DatasetError, match="COLMAP"):
        load_dataset(tmp_path)


def test_load_dataset_rejects_a_missing_directory(tmp_path):
    with pytest.raises(DatasetError, match="not a directory"):
        load_dataset(tmp_path / "missing")
