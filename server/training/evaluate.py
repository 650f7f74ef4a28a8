"""Evaluation protocol: median and mean position (m) and rotation (deg) error on held-out frames."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from server.data.scans import Dataset, Frame, scan_key, split
from server.training.samples import ImageCache
from shared.geometry import position_error, rotation_error_deg
from shared.models.apr import APR, normalize_quaternion
from shared.preprocess import normalize

FRAMES = ("heldout", "all")  # which frames of a scan `evaluate_dataset` reports: its held-out ones, or every one


def summarize(pos_err: np.ndarray, rot_err: np.ndarray) -> dict[str, float]:
    if len(pos_err) == 0:
        return {"median_m": float("nan"), "median_deg": float("nan"), "mean_m": float("nan"),
                "mean_deg": float("nan"), "n": 0}
    return {"median_m": float(np.median(pos_err)), "median_deg": float(np.median(rot_err)),
            "mean_m": float(np.mean(pos_err)), "mean_deg": float(np.mean(rot_err)), "n": int(len(pos_err))}


@torch.no_grad()
def predict(model: APR, frames: list[Frame], preprocess_conf: dict[str, Any], scene: str | None = None,
            cache: ImageCache | None = None, batch_size: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Predicted (t [n,3], unit q [n,4]) for frames, each through its scene's head (or ``scene``'s)."""
    cache = cache or ImageCache(preprocess_conf)
    model.eval()
    ts, qs = [], []
    for i in range(0, len(frames), batch_size):
        chunk = frames[i: i + batch_size]
        x = torch.from_numpy(np.stack([normalize(cache.get(f.image_path), preprocess_conf) for f in chunk]))
        heads = scene if scene is not None else [f.scene for f in chunk]
        if isinstance(heads, list) and len(model.scenes) == 1 and set(heads) - set(model.scenes):
            heads = None  # a one-head model answers for its dataset whatever the scene is called
        t, q = model(x, heads)
        ts.append(t.numpy())
        qs.append(normalize_quaternion(q).numpy())
    if not ts:
        return np.zeros((0, 3)), np.zeros((0, 4))
    return np.concatenate(ts), np.concatenate(qs)


def evaluate_model(model: APR, frames: list[Frame], preprocess_conf: dict[str, Any], scene: str | None = None,
                   cache: ImageCache | None = None) -> dict[str, float]:
    t, q = predict(model, frames, preprocess_conf, scene, cache)
    true_t = np.stack([f.pose.t for f in frames]) if frames else np.zeros((0, 3))
    true_q = np.stack([f.pose.q for f in frames]) if frames else np.zeros((0, 4))
    return summarize(position_error(t, true_t), rotation_error_deg(q, true_q))


def evaluate_dataset(model: APR, dataset: Dataset, preprocess_conf: dict[str, Any], split_seed: int = 0,
                     cache: ImageCache | None = None, scenes: list[str] | None = None,
                     frames: str = "heldout", exclude_scans: list[str] | tuple[str, ...] = ()) -> dict[str, Any]:
    """The paper's table: held-out error per scan, pooled over training scans and over inference scans.

    Only scans of scenes the model knows are evaluated (a one-head model stands for its dataset's scene).
    ``frames="all"``: every frame of each scan instead of its held-out ones, the whole condition, for a
    model that never trained on those scans (Train-only on the inference scans: its training frames make
    the training scans' figures meaningless, and any model that learnt from an inference scan has seen
    its learnable frames). ``exclude_scans`` (``scene/scan`` keys: the manifest's ``trained_scans`` there,
    `condo eval`) are left out and listed under ``excluded``.
    """
    if frames not in FRAMES:
        raise ValueError(f"frames={frames!r}: choose from {FRAMES}")
    cache = cache or ImageCache(preprocess_conf)
    known = scenes or [s for s in dataset.scenes if s in model.scenes] or dataset.scenes
    per_scan, pooled, excluded = {}, {"train": ([], []), "inference": ([], [])}, []
    parts = split(dataset, known, split_seed)
    for scan in dataset.scans:
        if scan.scene not in known:
            continue
        if scan_key(scan.scene, scan.name) in exclude_scans:
            excluded.append(scan.name)
            continue
        chosen = parts.heldout_of(scan.name) if frames == "heldout" else scan.frames
        t, q = predict(model, chosen, preprocess_conf, cache=cache)
        pe = position_error(t, np.stack([f.pose.t for f in chosen]))
        re = rotation_error_deg(q, np.stack([f.pose.q for f in chosen]))
        per_scan[scan.name] = {**summarize(pe, re), "role": scan.role, "scene": scan.scene}
        pooled[scan.role][0].append(pe)
        pooled[scan.role][1].append(re)
    out: dict[str, Any] = {"frames": frames}
    for role, (pes, res) in pooled.items():
        joined = [np.concatenate(x) if x else np.zeros(0) for x in (pes, res)]
        out[role] = summarize(*joined)
    out["scans"] = per_scan
    if exclude_scans:
        out["excluded"] = sorted(excluded)
    return out
