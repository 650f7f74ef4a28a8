"""One ConDo update round: a fixed compute budget spent on labelled and teacher-labelled images.

A round with N newly revealed images runs ``ceil(N * b * multiplier / batch)`` iterations, where ``b`` is
the initial training's iterations per labelled image (from the manifest). Each batch is drawn uniformly
from S ∪ Δ (ground truth on S, the teacher's pose on Δ: distillation); the caller passes a replay
buffer's contents instead when storage is bounded. The model, the learnable loss weights and the
optimizer state continue from the parent checkpoint.

A round is a pure function of its inputs (parent checkpoint, samples, N, conf, seed) and writes its
checkpoint to a temporary directory that is renamed into place at the end, so an interrupted round is
simply run again.
"""

from __future__ import annotations

import math
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from server.training import distributed
from server.training.samples import Sample, trained_scans
from server.training.train import merge_conf, position_normalization
from server.training.trainer import Trainer, lr_at, set_threads
from shared.checkpoint import load_checkpoint, read_manifest, save_checkpoint

default_conf: dict[str, Any] = {
    "budget_multiplier": 1.0,  # 1 = the paper's budget; 1/8, 1/100 for the budget sweep
    "batch_size": None,        # None: the initial training's batch size (the budget assumes it)
    "lr": 3e-4,                # a restart at the initial 1e-3 costs training-scan accuracy for a while
    "warmup_iters": 20,
    "weight_decay": 1e-4,
    "jitter": 0.3,
    "seed": 0,
    "threads": 1,              # torch intra-op threads; 2 spin-wait badly when the cores are shared (worker, CI)
    "step": "fast",            # server.training.trainer: "fast" | "reference"
    "compile": False,          # torch.compile the model
    "onnx": True,
    "processes": 1,            # data-parallel ranks (server.training.distributed); the global batch is unchanged
}


def round_iterations(num_new: int, budget_b: float, batch_size: int, multiplier: float = 1.0) -> int:
    """The paper's budget rule: N * b / batch iterations (rounded up; at least one when N > 0)."""
    if num_new <= 0:
        return 0
    return max(1, math.ceil(num_new * budget_b * multiplier / batch_size))


def uniform_batches(num_items: int, batch_size: int, iterations: int, seed: int):
    """Index batches drawn uniformly, with replacement, from all items (S ∪ Δ or the replay buffer)."""
    rng = np.random.default_rng(seed)
    for _ in range(iterations):
        yield rng.integers(0, num_items, size=batch_size)


def run_round(ckpt_dir: Path, labelled: list[Sample], pool: list[Sample], num_new: int, out_dir: Path,
              conf: dict[str, Any] | None = None, progress: Callable[[int, int, dict], None] | None = None,
              **manifest_fields: Any) -> dict[str, Any]:
    conf = merge_conf(default_conf, conf)
    rank, world = distributed.rank_and_world()
    if conf["processes"] > 1 and world == 1:  # start the ranks; rank 0 writes out_dir
        distributed.rank_slice([], conf["batch_size"] or read_manifest(ckpt_dir)["batch_size"], conf["processes"], 0)
        distributed.spawn(run_round, (ckpt_dir, labelled, pool, num_new, out_dir, conf), manifest_fields,
                          conf["processes"], conf["threads"],
                          poll=(lambda: progress(0, 0, {})) if progress else None)
        manifest = read_manifest(out_dir)
        return {"iterations": manifest["iterations"], "loss": manifest["round"]["loss_last"], "manifest": manifest}
    set_threads(conf["threads"])
    model, parent = load_checkpoint(ckpt_dir)
    batch = conf["batch_size"] or parent["batch_size"]
    iterations = round_iterations(num_new, parent["budget_b"], batch, conf["budget_multiplier"])
    data = list(labelled) + list(pool)
    if not data:
        raise ValueError("a round needs labelled or teacher-labelled samples")

    train_conf = {**parent.get("train_conf", {}), **conf}
    new_scenes = [s for s in dict.fromkeys(x.scene for x in data) if s not in model.scenes]
    if new_scenes and model.arch == "posenet":
        raise ValueError(f"samples of scenes {new_scenes} unknown to this {model.arch} model")
    trainer = Trainer(model, parent["preprocess"], train_conf)
    trainer.load_state(ckpt_dir)
    for scene in new_scenes:  # a new scene adds a head, normalised on its own labelled samples
        model.add_scene(scene)
        of_scene = [x for x in data if x.scene == scene]
        mean, scale = position_normalization([x for x in of_scene if x.source == "gt"] or of_scene, scene)
        model.set_position_normalization(scene, mean, scale)
        trainer.add_scene_head(scene)
    model.to(memory_format=torch.channels_last)
    distributed.wrap(trainer)
    if world > 1:  # the same global batches on every rank, each rank its slice; own augmentation stream
        trainer.generator.manual_seed(conf["seed"] * 1000 + rank)

    torch.manual_seed(conf["seed"])
    started, losses = time.time(), []
    for it, idx in enumerate(uniform_batches(len(data), batch, iterations, conf["seed"])):
        idx = distributed.rank_slice(idx, batch, world, rank)
        stats = trainer.step([data[i] for i in idx], lr_at(it, iterations, conf["lr"], conf["warmup_iters"]))
        losses.append(stats["loss"])
        if progress:
            progress(it + 1, iterations, stats)

    out_dir = Path(out_dir)
    if rank != 0:  # only rank 0 writes; the weights are the same on every rank
        return {"iterations": iterations, "loss": float(np.mean(losses[-20:])) if losses else None, "manifest": None}
    tmp = out_dir.with_name(out_dir.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    manifest = save_checkpoint(
        model.eval(), tmp, parent["preprocess"], onnx=conf["onnx"],
        parent_sha256=parent["weights_sha256"],
        parent_version=parent.get("version"),
        iterations=iterations,
        batch_size=batch,
        budget_b=parent["budget_b"],
        num_labelled=parent.get("num_labelled"),
        round={"num_new": num_new, "num_samples": len(data),
               "num_teacher": sum(x.source == "teacher" for x in data),
               "iterations": iterations, "budget_multiplier": conf["budget_multiplier"],
               "loss_first": float(np.mean(losses[:20])) if losses else None,
               "loss_last": float(np.mean(losses[-20:])) if losses else None,
               "seconds": round(time.time() - started, 1), "new_scenes": new_scenes, "processes": world},
        train_conf={k: v for k, v in train_conf.items() if k != "preprocess"},
        trained_scans=trained_scans(data, parent),
        **{"split_seed": parent.get("split_seed", 0), **manifest_fields},  # the split S and validation came from
    )
    trainer.save_state(tmp)
    shutil.rmtree(out_dir, ignore_errors=True)
    tmp.rename(out_dir)
    return {"iterations": iterations, "loss": manifest["round"]["loss_last"], "manifest": manifest}
