"""The optimisation step shared by Train-only training, ConDo rounds and the re-train baselines.

One `Trainer` owns the model, the learnable loss weights, the optimizer and the image cache; its state
(loss weights + optimizer) is saved beside each checkpoint so a round continues where the last one ended.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from server.training.loss import PoseLoss
from server.training.samples import ImageCache, Sample
from shared.models.apr import APR
from shared.preprocess import normalize

TRAINER_STATE = "trainer.pt"  # beside weights.pt: not published to clients, needed by the next round


def color_jitter(images: np.ndarray, rng: np.random.Generator, strength: float) -> np.ndarray:
    """Brightness, contrast and saturation each scaled by U(1 - s, 1 + s), per image (uint8 -> float32)."""
    x = images.astype(np.float32)
    if strength <= 0:
        return x
    b, c, s = (rng.uniform(1 - strength, 1 + strength, size=(3, len(x), 1, 1, 1))).astype(np.float32)
    x = x * b
    mean = x.mean(axis=(1, 2, 3), keepdims=True)
    x = (x - mean) * c + mean
    gray = x.mean(axis=3, keepdims=True)
    x = gray + (x - gray) * s
    return np.clip(x, 0, 255)


def set_threads(n: int) -> None:
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)


class Trainer:
    def __init__(self, model: APR, preprocess_conf: dict[str, Any], conf: dict[str, Any],
                 cache: ImageCache | None = None):
        self.model = model
        self.preprocess_conf = preprocess_conf
        self.conf = conf
        self.cache = cache or ImageCache(preprocess_conf)
        self.loss = PoseLoss(conf.get("s_t", 0.0), conf.get("s_r", -3.0))
        self.optimizer = self._make_optimizer()
        self.rng = np.random.default_rng(conf.get("seed", 0))

    def _param_groups(self) -> list[dict[str, Any]]:
        """[non-head weights, loss weights, one group per scene head in model order]: a stable layout
        that an optimizer state saved before a scene was added still loads into."""
        head_ids = {id(p) for p in self.model.heads.parameters()}
        core = [p for p in self.model.parameters() if id(p) not in head_ids]
        groups = [{"params": core, "weight_decay": self.conf["weight_decay"]},
                  {"params": list(self.loss.parameters()), "weight_decay": 0.0}]
        groups += [{"params": list(h.parameters()), "weight_decay": self.conf["weight_decay"]}
                   for h in self.model.heads.values()]
        return groups

    def _make_optimizer(self) -> torch.optim.Optimizer:
        return torch.optim.AdamW(self._param_groups(), lr=self.conf["lr"])

    def add_scene_head(self, scene: str) -> None:
        """After ``model.add_scene``: train the new head too, keeping the optimizer state of the others."""
        self.optimizer.add_param_group({"params": list(self.model.heads[scene].parameters()),
                                        "weight_decay": self.conf["weight_decay"], "lr": self.conf["lr"]})

    # --- state ----------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {"loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict()}

    def save_state(self, ckpt_dir: Path) -> None:
        torch.save(self.state_dict(), Path(ckpt_dir) / TRAINER_STATE)

    def load_state(self, ckpt_dir: Path) -> bool:
        """Loss weights and optimizer state of the parent; call before adding new scene heads."""
        path = Path(ckpt_dir) / TRAINER_STATE
        if not path.is_file():
            return False
        state = torch.load(path, map_location="cpu", weights_only=True)
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        return True

    # --- one step -------------------------------------------------------------------------------------
    def batch_tensors(self, samples: Sequence[Sample], augment: bool):
        images = self.cache.batch([s.image_path for s in samples])
        if augment:
            images = color_jitter(images, self.rng, self.conf.get("jitter", 0.0))
        x = torch.from_numpy(np.stack([normalize(im, self.preprocess_conf) for im in images]))
        t = torch.from_numpy(np.stack([s.pose.t for s in samples])).float()
        q = torch.from_numpy(np.stack([s.pose.q for s in samples])).float()
        return x.contiguous(memory_format=torch.channels_last), t, q

    def step(self, samples: Sequence[Sample], lr: float) -> dict[str, float]:
        self.model.train()
        for g in self.optimizer.param_groups:
            g["lr"] = lr
        x, t_true, q_true = self.batch_tensors(samples, augment=True)
        scenes = [s.scene for s in samples]
        t, q = self.model(x, scenes if len(set(scenes)) > 1 else scenes[0])
        scale = torch.stack([self.model.heads[s].position_scale for s in scenes]).view(-1, 1)
        loss, parts = self.loss(t, q, t_true, q_true, scale)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return {"loss": loss.item(), **parts}


def lr_at(iteration: int, total: int, base_lr: float, warmup: int) -> float:
    """Linear warm-up, then cosine decay to 5 % of the base rate over ``total`` iterations."""
    if iteration < warmup:
        return base_lr * (iteration + 1) / warmup
    progress = min(1.0, (iteration - warmup) / max(1, total - warmup))
    return base_lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * progress)))
