"""The optimisation step shared by Train-only training, ConDo rounds and the re-train baselines.

One `Trainer` owns the model, the learnable loss weights, the optimizer and the image cache; its state
(loss weights + optimizer) is saved beside each checkpoint so a round continues where the last one ended.

Two implementations of the same step (``conf["step"]``, docs/training.md "Step speed"):

* ``"fast"`` (default): the cache keeps each image as a uint8 RGB tensor; jitter and normalisation run as a
  few batched torch ops on the stacked batch (no per-image numpy float copies); multi-tensor (``foreach``)
  AdamW; denormals flushed during the step;
  glibc's allocator keeps freed activation buffers instead of handing them back to the kernel
  (`keep_freed_memory`); ``conf["compile"]`` optionally wraps the model in ``torch.compile``.
* ``"reference"``: the original numpy data path (per-image jitter, ``normalize`` per image) and AdamW's
  per-parameter loop. Same distributions, different random streams: not bit-identical to ``"fast"``.

With ``ddp`` (`server.training.distributed`), the forward goes through DistributedDataParallel and the
loss weights' gradients are averaged over the ranks by hand (they live outside the model).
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


def color_jitter_tensor(images: torch.Tensor, generator: torch.Generator, strength: float,
                        mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """uint8 [B, 3, h, w] RGB -> float32 normalised [B, 3, h, w] (channels_last): `color_jitter` then
    `normalize`, batched.

    Brightness b, contrast c and saturation s applied in turn are one affine map per image,
    y = s c b x + (1 - s) c b gray(x) + (1 - c) b mean(x) (gray: the mean over channels), so the batch is
    read in about five passes instead of a dozen; same draws, equal to the step-by-step form to rounding.

    In channels-last memory the 3 channels are the innermost dimension, and an op that broadcasts over
    them (a per-channel mean, a grey image added to every channel, a reduction over channels) runs
    element by element: about 12 of the step's ~160 ms on the AVX2 VM. So each pass here is written
    over contiguous rows instead (the channel sum by hand, the grey image expanded to three channels, the
    per-channel constants tiled along a row): the same operations on the same values in the same order,
    so the result is bit for bit what the broadcasting form gives (`tests/server/training/test_fast_step.py`).
    ``images`` must be uint8: the conversion is then a copy, which the normalisation writes in place."""
    if images.dtype != torch.uint8:
        raise TypeError(f"color_jitter_tensor takes uint8 images, not {images.dtype}")
    x = images.to(dtype=torch.float32, memory_format=torch.channels_last)
    batch, _, h, w = x.shape
    if strength > 0:
        b, c, s = torch.rand(3, len(x), 1, 1, 1, generator=generator) * (2 * strength) + (1 - strength)
        hwc = x.permute(0, 2, 3, 1)                          # [B, h, w, 3], contiguous
        gray = (hwc[..., 0] + hwc[..., 1] + hwc[..., 2]).div_(3).unsqueeze(1)  # [B, 1, h, w]: mean over channels
        offset = (1 - c) * b * gray.mean(dim=(2, 3), keepdim=True)
        gray = gray.mul_((1 - s) * c * b).expand(batch, 3, h, w).contiguous(memory_format=torch.channels_last)
        x = torch.addcmul(offset, x, s * c * b).add_(gray).clamp_(0, 255)
    rows = x.permute(0, 2, 3, 1).view(batch * h, w * 3)     # the same memory, one image row per row
    rows.sub_(mean.reshape(3).repeat(w)).div_(std.reshape(3).repeat(w))
    return x


# glibc mallopt parameters (malloc.h): allocations below the mmap threshold come from the heap, and the heap
# is shrunk only when more than the trim threshold is free at its top
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
KEEP_FREED = {"mmap_threshold": 32 << 20,   # glibc's documented maximum; a batch's largest activation is ~10 MB
              "trim_threshold": 512 << 20}  # freed memory a training process may keep for the next step


def keep_freed_memory() -> bool:
    """Process-wide: let glibc reuse freed activation buffers instead of unmapping/trimming and page-faulting
    them back every step (a posetransformer step took ~6000 minor page faults, 24 MB zeroed by the kernel;
    ~400 after this). A no-op returning False where the C library is not glibc."""
    import ctypes

    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, KEEP_FREED["mmap_threshold"])
                and mallopt(_M_TRIM_THRESHOLD, KEEP_FREED["trim_threshold"]))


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
        self.fast = conf.get("step", "fast") == "fast"
        if conf.get("step", "fast") not in ("fast", "reference"):
            raise ValueError(f"step {conf['step']!r}: choose 'fast' or 'reference'")
        self.optimizer = self._make_optimizer()
        self.rng = np.random.default_rng(conf.get("seed", 0))
        self.generator = torch.Generator().manual_seed(int(conf.get("seed", 0)))
        self._mean = torch.tensor(preprocess_conf["mean"], dtype=torch.float32).view(1, 3, 1, 1)
        self._std = torch.tensor(preprocess_conf["std"], dtype=torch.float32).view(1, 3, 1, 1)
        self.forward_model: torch.nn.Module = model  # the DDP wrapper when data-parallel
        self.world_size = 1
        if self.fast:
            keep_freed_memory()
            if conf.get("compile"):
                self.forward_model = torch.compile(model)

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

    def _optimizer_impl(self) -> dict[str, bool | None]:
        """foreach (fast) or the per-parameter loop (reference). ``fused=True`` was 3x cheaper per
        optimizer step but is not used: a round regression test failed with it (docs/training.md)."""
        return {"fused": None, "foreach": True} if self.fast else {"fused": None, "foreach": False}

    def _make_optimizer(self) -> torch.optim.Optimizer:
        return torch.optim.AdamW(self._param_groups(), lr=self.conf["lr"], **self._optimizer_impl())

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
        for group in self.optimizer.param_groups:  # the saved groups carry the parent's implementation flags
            group.update(self._optimizer_impl())
        return True

    # --- one step -------------------------------------------------------------------------------------
    def batch_tensors(self, samples: Sequence[Sample], augment: bool):
        """-> x [B, 3, h, w] float32 normalised RGB (channels_last), t [B, 3], q [B, 4]."""
        strength = self.conf.get("jitter", 0.0) if augment else 0.0
        if self.fast:
            x = color_jitter_tensor(self.cache.batch_tensor([s.image_path for s in samples]), self.generator,
                                    strength, self._mean, self._std)
        else:
            images = color_jitter(self.cache.batch([s.image_path for s in samples]), self.rng, strength)
            x = torch.from_numpy(np.stack([normalize(im, self.preprocess_conf) for im in images]))
        t = torch.from_numpy(np.stack([s.pose.t for s in samples])).float()
        q = torch.from_numpy(np.stack([s.pose.q for s in samples])).float()
        return x.contiguous(memory_format=torch.channels_last), t, q

    def step(self, samples: Sequence[Sample], lr: float) -> dict[str, float]:
        """One optimisation step. The fast step flushes denormals while it runs and restores IEEE
        behaviour after: the flag is the calling thread's processor state, and left on it would change the
        arithmetic of whatever else runs in the process (a server, a test)."""
        if not self.fast:
            return self._step(samples, lr)
        torch.set_flush_denormal(True)
        try:
            return self._step(samples, lr)
        finally:
            torch.set_flush_denormal(False)

    def _step(self, samples: Sequence[Sample], lr: float) -> dict[str, float]:
        self.model.train()
        for g in self.optimizer.param_groups:
            g["lr"] = lr
        x, t_true, q_true = self.batch_tensors(samples, augment=True)
        scenes = [s.scene for s in samples]
        t, q = self.forward_model(x, scenes if len(set(scenes)) > 1 else scenes[0])
        scale = torch.stack([self.model.heads[s].position_scale for s in scenes]).view(-1, 1)
        loss, parts = self.loss(t, q, t_true, q_true, scale)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.world_size > 1:  # DDP averaged the model's gradients; the loss weights are ours to average
            import torch.distributed as dist

            for p in self.loss.parameters():
                dist.all_reduce(p.grad)
                p.grad.div_(self.world_size)
        self.optimizer.step()
        return {"loss": loss.item(), **parts}


def lr_at(iteration: int, total: int, base_lr: float, warmup: int) -> float:
    """Linear warm-up, then cosine decay to 5 % of the base rate over ``total`` iterations."""
    if iteration < warmup:
        return base_lr * (iteration + 1) / warmup
    progress = min(1.0, (iteration - warmup) / max(1, total - warmup))
    return base_lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * progress)))


def annealed_at(total: int, warmup: int, fraction: float) -> int:
    """The first iteration at which `lr_at` has decayed to ``fraction`` of the base rate (0.05 <= fraction < 1)."""
    progress = math.acos(2 * (fraction - 0.05) / 0.95 - 1) / math.pi
    return warmup + math.ceil(progress * max(1, total - warmup))
