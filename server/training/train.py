"""Train an APR from scratch to convergence: the Train-only model and the re-train baselines.

Early stopping on a validation split decides convergence; the iterations it took give the budget
``b = iterations * batch / |S|`` (iterations per labelled image) that every later ConDo round is
allotted per new image.
"""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from server.data.scans import Dataset, split
from server.training import MAX_ITERS
from server.training.evaluate import evaluate_model
from server.training.samples import ImageCache, Sample, samples_from_frames, trained_scans
from server.training.trainer import Trainer, lr_at, set_threads
from shared.checkpoint import save_checkpoint
from shared.models.apr import build_model
from shared.models.backbones import default_backbone
from shared.preprocess import default_conf as default_preprocess

logger = logging.getLogger(__name__)

default_conf: dict[str, Any] = {
    "arch": "posenet",
    "backbone": "small",      # from scratch: "small" | "resnet-tiny-se" (2x faster step, equal accuracy on posenet;
                              # docs/models.md "Backbones") | "resnet-lean" (the same for AVX2-only CPUs) |
                              # "resnet-tiny"; "lite0" (ImageNet weights); "auto"
    "pretrained": True,       # load ImageNet weights when the backbone has them
    "scene": None,            # one scene of the dataset; None: the first (posenet) or all (posetransformer)
    "batch_size": 32,
    "lr": 1e-3,
    "weight_decay": 1e-4,
    "warmup_iters": 50,
    "max_iters": MAX_ITERS,   # hard cap; early stopping usually ends sooner
    "min_iters": 0,
    "eval_every": 200,
    "patience": 4,            # evaluations without a better validation error before stopping
    "early_stop": True,       # False: run exactly max_iters (the fixed-budget re-train)
    "jitter": 0.3,            # colour jitter strength
    "s_t": 0.0,               # initial learnable loss weights
    "s_r": -3.0,
    "seed": 0,
    "split_seed": 0,          # the held-out protocol's seed
    "threads": 1,              # torch intra-op threads; 2 spin-wait badly when the cores are shared (worker, CI)
    "step": "fast",           # "fast" (uint8 tensor cache, batched jitter, foreach AdamW) | "reference"
    "compile": False,         # torch.compile the model (inductor); measured slower on this CPU (docs/training.md)
    "onnx": True,
    "preprocess": default_preprocess,
}


def merge_conf(base: dict[str, Any], conf: dict[str, Any] | None) -> dict[str, Any]:
    unknown = set(conf or {}) - set(base)
    if unknown:
        raise ValueError(f"unknown conf keys {sorted(unknown)}; known: {sorted(base)}")
    return {**base, **(conf or {})}


def position_normalization(samples: list[Sample], scene: str) -> tuple[np.ndarray, float]:
    """Centre on the mean training position; scale by a quarter of the extent (about 10 m for 40 m)."""
    centres = np.stack([s.pose.t for s in samples if s.scene == scene])
    extent = float(np.linalg.norm(centres.max(0) - centres.min(0)))
    return centres.mean(0), max(extent / 4, 0.1)


def train_samples(samples: list[Sample], validation: list, out_dir: Path, conf: dict[str, Any] | None = None,
                  progress: Callable[[int, int, dict], None] | None = None, **manifest_fields: Any) -> dict:
    """Train a fresh model on ``samples`` (validation: frames with ground truth) and save a checkpoint."""
    conf = merge_conf(default_conf, conf)
    set_threads(conf["threads"])
    import torch

    torch.manual_seed(conf["seed"])
    scenes = list(dict.fromkeys(s.scene for s in samples))
    backbone = default_backbone() if conf["backbone"] == "auto" else conf["backbone"]
    model = build_model(conf["arch"], backbone=backbone, scenes=scenes, pretrained=conf["pretrained"])
    for scene in scenes:
        mean, scale = position_normalization(samples, scene)
        model.set_position_normalization(scene, mean, scale)
    model = model.to(memory_format=torch.channels_last)
    cache = ImageCache(conf["preprocess"])
    trainer = Trainer(model, conf["preprocess"], conf, cache)
    rng = np.random.default_rng(conf["seed"])

    best = {"score": float("inf"), "iteration": 0, "state": None, "metrics": {}}
    stale, iteration, started = 0, 0, time.time()
    total, batch = conf["max_iters"], conf["batch_size"]
    history = []
    while iteration < total:
        idx = rng.integers(0, len(samples), size=batch)
        lr = lr_at(iteration, total, conf["lr"], conf["warmup_iters"])
        stats = trainer.step([samples[i] for i in idx], lr)
        iteration += 1
        if progress:
            progress(iteration, total, stats)
        if conf["early_stop"] and validation and (iteration % conf["eval_every"] == 0 or iteration == total):
            metrics = evaluate_model(model, validation, conf["preprocess"], cache=cache)
            history.append({"iteration": iteration, **metrics, "loss": stats["loss"]})
            logger.info("iteration %d: validation median %.3f m %.2f deg", iteration, metrics["median_m"],
                        metrics["median_deg"])
            score = metrics["median_m"] + metrics["mean_m"] * 0.5
            if score < best["score"]:
                best = {"score": score, "iteration": iteration, "metrics": metrics,
                        "state": copy.deepcopy(model.state_dict()),
                        "trainer": copy.deepcopy(trainer.state_dict())}
                stale = 0
            else:
                stale += 1
                if stale >= conf["patience"] and iteration >= conf["min_iters"]:
                    break
    if best["state"] is not None:
        model.load_state_dict(best["state"])
        trainer.optimizer.load_state_dict(best["trainer"]["optimizer"])
        trainer.loss.load_state_dict(best["trainer"]["loss"])
        converged_at = best["iteration"]
    else:
        converged_at = iteration
    num_labelled = len(samples)
    manifest = save_checkpoint(
        model.eval(), out_dir, conf["preprocess"], onnx=conf["onnx"],
        parent_version=None,
        iterations=converged_at,
        iterations_run=iteration,
        batch_size=batch,
        num_labelled=num_labelled,
        budget_b=converged_at * batch / max(1, num_labelled),
        metrics={"validation": best["metrics"]},
        history=history,
        train_seconds=round(time.time() - started, 1),
        train_conf={k: v for k, v in conf.items() if k != "preprocess"},
        split_seed=conf["split_seed"],
        trained_scans=trained_scans(samples),
        **manifest_fields,
    )
    trainer.save_state(out_dir)
    return manifest


def train_model(dataset: Dataset, arch: str, out_dir: Path, conf: dict[str, Any] | None = None,
                progress: Callable[[int, int, dict], None] | None = None) -> dict:
    """Train-only: the training scans' learnable frames (held-out and validation chunks excluded).

    posenet learns one scene (``conf["scene"]``, default the first); posetransformer learns every scene
    of the dataset, one head each, unless a scene is named.
    """
    conf = {**(conf or {}), "arch": arch}
    if conf.get("scene"):
        scenes = [conf["scene"]]
    else:
        scenes = dataset.scenes if arch == "posetransformer" else dataset.scenes[:1]
    parts = split(dataset, scenes, conf.get("split_seed", default_conf["split_seed"]))
    if not parts.train:
        raise ValueError(f"dataset {dataset.root} has no training scans for scene(s) {scenes}")
    return train_samples(samples_from_frames(parts.train), parts.validation, out_dir, conf, progress,
                         dataset=str(dataset.root))
