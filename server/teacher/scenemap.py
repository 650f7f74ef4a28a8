"""The teacher's map of one scene: posed images, their triangulated keypoints, 3D points, retrieval index.

Stored as one ``.npz`` (no pickle) with a JSON header that names the format and version, so a map written
by another version is refused with a clear message instead of being misread. `export_colmap` writes the
map as a COLMAP text model (cameras.txt, images.txt, points3D.txt) for inspection in COLMAP's GUI.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from server.data.scans import Intrinsics
from shared.geometry import Pose

MAP_FORMAT = "condo-teacher-map"
MAP_VERSION = 1


class MapError(ValueError):
    """A map file that is missing, corrupt, or of another format version."""


@dataclass
class SceneMap:
    scene: str
    intrinsics: Intrinsics           # of the map images (all one size)
    names: list[str]                 # frame keys, "scan/000123"
    poses: list[Pose]
    keypoints: np.ndarray            # [N, 2] float32, COLMAP pixels; only keypoints with a 3D point
    descriptors: np.ndarray          # [N, 128] float16 RootSIFT
    point_ids: np.ndarray            # [N] int32 index into points3d
    image_offsets: np.ndarray        # [M + 1]: image i owns rows image_offsets[i]:image_offsets[i+1]
    points3d: np.ndarray             # [P, 3] float64, world
    codebook: np.ndarray             # [K, 128] float32 VLAD words
    global_descriptors: np.ndarray   # [M, D] float32 VLAD of every map image
    conf: dict = field(default_factory=dict)
    refine: SceneMap | None = None   # a second map of the same frames with other features (hloc "refine")

    @property
    def num_images(self) -> int:
        return len(self.names)

    def image_rows(self, i: int) -> slice:
        return slice(int(self.image_offsets[i]), int(self.image_offsets[i + 1]))

    def stats(self) -> dict:
        track_lengths = np.bincount(self.point_ids, minlength=len(self.points3d)) if len(self.points3d) else []
        return {"scene": self.scene, "images": self.num_images, "points3d": int(len(self.points3d)),
                "observations": int(len(self.point_ids)),
                "mean_track_length": float(np.mean(track_lengths)) if len(self.points3d) else 0.0}


ARRAYS = ("keypoints", "descriptors", "point_ids", "image_offsets", "points3d", "codebook", "global_descriptors")


def _header(scene_map: SceneMap) -> dict:
    return {"scene": scene_map.scene, "intrinsics": scene_map.intrinsics.to_dict(), "names": scene_map.names,
            "conf": scene_map.conf, "stats": scene_map.stats()}


def _arrays(scene_map: SceneMap, prefix: str = "") -> dict:
    return {prefix + "poses": np.stack([p.to_vector() for p in scene_map.poses]),
            **{prefix + k: getattr(scene_map, k) for k in ARRAYS}}


def save_map(scene_map: SceneMap, path: Path) -> Path:
    """Write atomically (temporary file, then rename), so a crash never leaves half a map. A refinement map
    (``scene_map.refine``) goes into the same file, its arrays prefixed ``refine.``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = {"format": MAP_FORMAT, "version": MAP_VERSION, **_header(scene_map)}
    arrays = _arrays(scene_map)
    if scene_map.refine is not None:
        header["refine"] = _header(scene_map.refine)
        arrays.update(_arrays(scene_map.refine, "refine."))
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, header=np.array(json.dumps(header)), **arrays)
    os.replace(tmp, path)
    return path


def read_header(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise MapError(f"{path}: no such map file")
    try:
        with np.load(path, allow_pickle=False) as z:
            header = json.loads(str(z["header"]))
    except (OSError, ValueError, KeyError) as e:
        raise MapError(f"{path}: not a teacher map ({e})") from e
    if header.get("format") != MAP_FORMAT:
        raise MapError(f"{path}: format {header.get('format')!r} is not {MAP_FORMAT!r}")
    if header.get("version") != MAP_VERSION:
        raise MapError(f"{path}: map version {header.get('version')} but this code reads version "
                       f"{MAP_VERSION}; rebuild it with `condo teacher build-map`")
    return header


def _scene_map(header: dict, arrays: dict, prefix: str = "") -> SceneMap:
    return SceneMap(
        scene=header["scene"], intrinsics=Intrinsics(**header["intrinsics"]), names=list(header["names"]),
        poses=[Pose.from_vector(v) for v in arrays[prefix + "poses"]], conf=header["conf"],
        **{k: arrays[prefix + k] for k in ARRAYS})


def load_map(path: Path) -> SceneMap:
    header = read_header(path)
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k != "header"}
    scene_map = _scene_map(header, arrays)
    if "refine" in header:
        scene_map.refine = _scene_map(header["refine"], arrays, "refine.")
    return scene_map


def export_colmap(scene_map: SceneMap, out_dir: Path) -> Path:
    """A COLMAP text model: one PINHOLE camera, the posed images with their 2D points, the 3D points."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    k = scene_map.intrinsics
    (out_dir / "cameras.txt").write_text(
        "# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        f"1 PINHOLE {k.width} {k.height} " + " ".join(repr(float(v)) for v in (k.fx, k.fy, k.cx, k.cy)) + "\n")
    tracks: list[list[str]] = [[] for _ in range(len(scene_map.points3d))]
    lines = ["# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "# POINTS2D[] as (X, Y, POINT3D_ID)"]
    for i, (name, pose) in enumerate(zip(scene_map.names, scene_map.poses, strict=True)):
        q, t = pose.to_world_to_cam()
        lines.append(" ".join([str(i + 1), *map(repr, map(float, q)), *map(repr, map(float, t)), "1",
                               name.replace("/", "_") + ".png"]))
        rows = scene_map.image_rows(i)
        obs = []
        for j, (xy, pid) in enumerate(zip(scene_map.keypoints[rows], scene_map.point_ids[rows], strict=True)):
            obs.append(f"{float(xy[0])!r} {float(xy[1])!r} {int(pid) + 1}")
            tracks[int(pid)].append(f"{i + 1} {j}")
        lines.append(" ".join(obs))
    (out_dir / "images.txt").write_text("\n".join(lines) + "\n")
    point_lines = ["# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"]
    for pid, (xyz, track) in enumerate(zip(scene_map.points3d, tracks, strict=True)):
        x, y, z = map(float, xyz)
        point_lines.append(f"{pid + 1} {x!r} {y!r} {z!r} 128 128 128 0 " + " ".join(track))
    (out_dir / "points3D.txt").write_text("\n".join(point_lines) + "\n")
    return out_dir
