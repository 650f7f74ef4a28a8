"""generate(): build the worlds of a preset, render every scan with 2 worker processes and write a
7-Scenes-layout dataset plus ``condo.json``. Deterministic per seed (same seed -> same bytes).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from . import conditions, render, trajectory, world
from .presets import INTRINSICS, PRESETS

default_conf = {"workers": 2, "chunksize": 4}

_WORLDS: dict[str, world.World] = {}


def build_world(name: str, spec: dict, seed: int) -> world.World:
    """World for one scene of a preset (deterministic in seed and scene name)."""
    if spec["builder"] == "room":
        return world.build_room(name, seed, spec.get("conf"))
    return world.build_block(name, seed, spec.get("conf"))


def occluders(w: world.World, scan_idx: int, frame: int, cam: np.ndarray, n: int, seed: int
              ) -> list[world.Plane]:
    """Moving boxes (cars on the road, people on the pavement / in the room) for one frame.

    Each occluder has a seeded start and speed per scan, so it moves consistently across frames;
    occluders closer than 3.5 m to the camera are dropped so none fills the whole view."""
    out: list[world.Plane] = []
    for j in range(n):
        rng = world.scene_rng(seed, w.name, 7, scan_idx, j)
        person = rng.random() < 0.4 or w.kind == "indoor"
        if w.kind == "indoor":
            th = rng.uniform(0, 2 * np.pi) + frame * rng.uniform(-0.02, 0.02)
            pos = np.array([w.path["rx"] * 1.25 * np.cos(th), w.path["ry"] * 1.25 * np.sin(th)])
            yaw = th
        else:
            p = w.path
            L = world.loop_length(p["half_x"], p["half_y"], p["corner_radius"])
            speed = rng.uniform(0.5, 1.5) if person else rng.uniform(2.0, 5.0)
            s = rng.uniform(0, L) + speed * frame * rng.choice([-1, 1])
            P, T = world._rounded_rect(p["half_x"], p["half_y"], p["corner_radius"], np.array([s]))
            lat = (p["road_width"] / 2 + 1.2) * rng.choice([-1, 1]) if person else rng.choice([-1.8, 1.8])
            pos = P[0] + np.array([T[0, 1], -T[0, 0]]) * lat
            yaw = float(np.arctan2(T[0, 1], T[0, 0]))
        if np.linalg.norm(pos - cam[:2]) < 3.5:
            continue
        size = (0.5, 0.4, rng.uniform(1.5, 1.9)) if person else (rng.uniform(3.8, 4.6), 1.8, rng.uniform(1.4, 1.7))
        out += world.box_planes(tuple(pos), size, yaw, rng)
    return out


def street_lights(w: world.World, cam: np.ndarray, spacing_m: float, nearest: int = 8) -> np.ndarray:
    """Lamp heads [n, 3] (m) 4.5 m above both kerbs every `spacing_m` along the loop, staggered; the
    `nearest` to the camera (the rest add little light and cost time)."""
    p = w.path
    length = world.loop_length(p["half_x"], p["half_y"], p["corner_radius"])
    s = np.arange(0.0, length, spacing_m)
    P, T = world._rounded_rect(p["half_x"], p["half_y"], p["corner_radius"], np.concatenate([s, s + spacing_m / 2]))
    side = np.r_[np.ones(len(s)), -np.ones(len(s))][:, None] * (p["road_width"] / 2 + 0.4)
    xy = P + np.stack([T[:, 1], -T[:, 0]], axis=1) * side
    heads = np.hstack([xy, np.full((len(xy), 1), 4.5)])
    order = np.argsort(np.linalg.norm(heads[:, :2] - cam[:2], axis=1), kind="stable")[:nearest]
    return heads[order]


def _init(worlds: dict[str, world.World]) -> None:
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    import cv2

    cv2.setNumThreads(1)
    _WORLDS.clear()
    _WORLDS.update(worlds)


def render_frame(w: world.World, cond: dict, c2w: np.ndarray, intr: dict, seed: int, scan_idx: int,
                 frame: int, return_buffers: bool = False):
    """Render one frame of a scan (active construction elements + per-frame occluders)."""
    active = set(cond.get("construction", []))
    planes = [p for p in w.planes if p.kind != "construction" or p.tag in active]
    planes += occluders(w, scan_idx, frame, c2w[:3, 3], int(cond.get("occluders", 0)), seed)
    L = conditions.resolve(cond)
    L["lit_seed"] = scan_idx * 7919 + seed
    if w.kind == "outdoor" and float(cond.get("street_lights", 0.0)) > 0:
        L["street_light_heads"] = street_lights(w, c2w[:3, 3], float(cond.get("street_light_spacing_m", 14.0)))
    rng = world.scene_rng(seed, w.name, 11, scan_idx, frame)
    return render.shade(w, planes, c2w, intr, L, rng, return_buffers=return_buffers)


def _task(args) -> int:
    scene, cond, c2w, intr, seed, scan_idx, frame, path = args
    import cv2

    img = render_frame(_WORLDS[scene], cond, c2w, intr, seed, scan_idx, frame)
    cv2.imwrite(path, img)
    return frame


def write_pose(path: Path, c2w: np.ndarray) -> None:
    """7-Scenes pose file: 4 rows of 4 floats, camera-to-world, metres (17 digits: exact round trip)."""
    path.write_text("".join(" ".join(f"{x:.17g}" for x in row) + "\n" for row in c2w))


def stale_render(preset: str, seed: int, meta: dict) -> str | None:
    """Why a render's ``condo.json`` (``meta``) is not what ``generate(preset, seed=seed)`` renders now, or
    None when it is: its preset, seed and its scans' roles and frame counts are compared (caches keyed by
    preset name and seed must not reuse another render or an older version of the preset's)."""
    if (meta.get("preset"), meta.get("seed")) != (preset, seed):
        return f"it holds preset {meta.get('preset')!r} seed {meta.get('seed')}, not {preset!r} seed {seed}"
    rendered = [(scan["role"], scan["num_frames"]) for scan in meta["scans"]]
    wanted = [(scan["role"], scan["num_frames"]) for _, scan in PRESETS[preset]["scans"]]
    if rendered != wanted:
        return (f"it was rendered by an older {preset!r} preset (frames per scan {[n for _, n in rendered]}; "
                f"the preset now renders {[n for _, n in wanted]})")
    return None


def generate(preset: str, out_dir: Path, seed: int = 0, progress: Callable[[int, int], None] | None = None,
             conf: dict | None = None) -> Path:
    """Generate a preset into out_dir; returns the path of condo.json.

    progress(done, total) is called in the main process after each rendered frame."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    conf = {**default_conf, **(conf or {})}
    spec = PRESETS[preset]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    multi = len(spec["scenes"]) > 1
    worlds = {name: build_world(name, s, seed) for name, s in spec["scenes"].items()}
    intr = dict(INTRINSICS)
    scans_json, tasks, centres = [], [], {n: [] for n in worlds}
    seq_count = {n: 0 for n in worlds}
    splits = {n: {"train": [], "inference": []} for n in worlds}  # roles as server.data.scans.ROLES
    for scan_idx, (scene, sc) in enumerate(spec["scans"]):
        seq_count[scene] += 1
        k = seq_count[scene]
        name = f"seq-{k:02d}"
        rel = f"{scene}/{name}" if multi else name
        d = out_dir / rel
        d.mkdir(parents=True, exist_ok=True)
        rng = world.scene_rng(seed, scene, 3, scan_idx)
        P = trajectory.poses(worlds[scene], sc["num_frames"], rng, sc["trajectory"])
        centres[scene].append(P[:, :3, 3])
        splits[scene][sc["role"]].append(f"sequence{k}")
        for i, c2w in enumerate(P):
            write_pose(d / f"frame-{i:06d}.pose.txt", c2w)
            tasks.append((scene, sc["conditions"], c2w, intr, seed, scan_idx, i, str(d / f"frame-{i:06d}.color.png")))
        scans_json.append({"name": rel, "scene": scene, "path": rel, "role": sc["role"],
                           "num_frames": sc["num_frames"], "conditions": sc["conditions"],
                           "trajectory": {**trajectory.default_conf, **sc["trajectory"]},
                           "description": sc["description"]})
    for scene in worlds:
        base = out_dir / scene if multi else out_dir
        (base / "TrainSplit.txt").write_text("".join(s + "\n" for s in splits[scene]["train"]))
        (base / "TestSplit.txt").write_text("".join(s + "\n" for s in splits[scene]["inference"]))
    total = len(tasks)
    old = os.environ.get("OPENBLAS_NUM_THREADS")
    os.environ["OPENBLAS_NUM_THREADS"] = "1"  # inherited by spawned workers before numpy loads
    try:
        if conf["workers"] <= 1:
            _init(worlds)
            for n, t in enumerate(tasks, 1):
                _task(t)
                if progress:
                    progress(n, total)
        else:
            ctx = mp.get_context("spawn")
            with ProcessPoolExecutor(conf["workers"], mp_context=ctx, initializer=_init, initargs=(worlds,)) as ex:
                for n, _ in enumerate(ex.map(_task, tasks, chunksize=conf["chunksize"]), 1):
                    if progress:
                        progress(n, total)
    finally:
        if old is None:
            os.environ.pop("OPENBLAS_NUM_THREADS", None)
        else:
            os.environ["OPENBLAS_NUM_THREADS"] = old
    meta = {
        "format": "condo/1", "preset": preset, "seed": int(seed), "intrinsics": intr,
        "scenes": {n: {"extent_m": round(trajectory.extent(np.concatenate(centres[n])), 3), "kind": w.kind,
                       "root": n if multi else "."} for n, w in worlds.items()},
        "scans": scans_json,
        "conventions": {
            "world": "right-handed, metres, z up, ground plane z=0",
            "camera": "OpenCV/COLMAP axes: x right, y down, z forward",
            "pose_file": "4x4 camera-to-world [R_wc | c], c = camera centre in world (m)",
            "pixel_centre": "pixel (col,row) centre at (col+0.5,row+0.5) in intrinsics coordinates (COLMAP)",
            "extent_m": "diagonal of the axis-aligned bounding box of all camera centres of the scene",
            "image": "PNG, 8-bit BGR as written by cv2.imwrite",
        },
    }
    path = out_dir / "condo.json"
    path.write_text(json.dumps(meta, indent=1))
    return path
