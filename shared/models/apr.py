"""Absolute pose regressors f = h o g: a backbone g and per-scene regression heads h.

* ``posenet``: global-pooled backbone features -> FC -> position (3) + quaternion (4). One scene.
* ``posetransformer``: backbone feature tokens -> a small transformer encoder with two learned query
  tokens (position, orientation) -> one regression head per scene; ``add_scene`` adds a head and leaves
  the others' weights untouched (the paper's multi-scene Pose-Transformer).

Heads hold their scene's position normalisation as buffers (positions are regressed centred on the
training mean and divided by a scale), so the model's output is metric world coordinates and an ONNX
export carries everything a client needs. Outputs follow shared.geometry: camera centre t and the raw
(unnormalised) camera-to-world quaternion, wxyz.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from shared.models.backbones import build_backbone


class PoseHead(nn.Module):
    """Regresses (t, q) for one scene from a position feature and an orientation feature."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.position = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, 3))
        self.orientation = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, 4))
        self.register_buffer("position_mean", torch.zeros(3))
        self.register_buffer("position_scale", torch.ones(1))
        with torch.no_grad():  # start at the scene centre, looking along the identity rotation
            self.position[-1].weight.mul_(0.1)
            self.position[-1].bias.zero_()
            self.orientation[-1].weight.mul_(0.1)
            self.orientation[-1].bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0]))

    def forward(self, position_feature: torch.Tensor, orientation_feature: torch.Tensor):
        t = self.position_mean + self.position_scale * self.position(position_feature)
        return t, self.orientation(orientation_feature)

    def normalize_position(self, t: torch.Tensor) -> torch.Tensor:
        return (t - self.position_mean) / self.position_scale


class APR(nn.Module):
    """Shared interface: ``forward(images, scene)`` -> (t [B,3] metric, q [B,4] raw wxyz)."""

    arch: str = ""

    def __init__(self, backbone: str, scenes: Sequence[str], pretrained: bool, head_hidden: int):
        super().__init__()
        if not scenes:
            raise ValueError("a model needs at least one scene")
        self.backbone_name = backbone
        self.head_hidden = head_hidden
        self.backbone = build_backbone(backbone, pretrained)
        self.heads = nn.ModuleDict()

    @property
    def scenes(self) -> list[str]:
        return list(self.heads.keys())

    def config(self) -> dict[str, Any]:
        """Constructor arguments, recorded in the checkpoint manifest to rebuild the model."""
        return {"arch": self.arch, "backbone": self.backbone_name, "scenes": self.scenes,
                "head_hidden": self.head_hidden}

    def features(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def head(self, scene: str | None) -> PoseHead:
        if scene is None:
            if len(self.heads) != 1:
                raise ValueError(f"model has scenes {self.scenes}: name one")
            scene = self.scenes[0]
        if scene not in self.heads:
            raise KeyError(f"unknown scene {scene!r}; model has {self.scenes}")
        return self.heads[scene]

    def forward(self, images: torch.Tensor, scene: str | Sequence[str] | None = None):
        fp, fo = self.features(images)
        if scene is None or isinstance(scene, str):
            return self.head(scene)(fp, fo)
        # a mixed batch (replay over several scenes): each sample through its own scene's head
        t = images.new_empty(images.shape[0], 3)
        q = images.new_empty(images.shape[0], 4)
        for name in dict.fromkeys(scene):
            idx = torch.tensor([i for i, s in enumerate(scene) if s == name], device=images.device)
            t[idx], q[idx] = self.head(name)(fp[idx], fo[idx])
        return t, q

    def set_position_normalization(self, scene: str, mean: Sequence[float], scale: float) -> None:
        head = self.head(scene)
        head.position_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
        head.position_scale.fill_(float(scale))


class PoseNet(APR):
    arch = "posenet"

    def __init__(self, backbone: str = "small", scenes: Sequence[str] = ("scene",), pretrained: bool = True,
                 head_hidden: int = 256):
        super().__init__(backbone, scenes, pretrained, head_hidden)
        if len(scenes) != 1:
            raise ValueError("posenet regresses one scene; use posetransformer for several")
        self.dropout = nn.Dropout(0.1)
        self.heads[scenes[0]] = PoseHead(self.backbone.out_channels, head_hidden)

    def features(self, images):
        f = self.dropout(F.adaptive_avg_pool2d(self.backbone(images), 1).flatten(1))
        return f, f

    def add_scene(self, name: str) -> None:
        raise ValueError("posenet has one regression head; a new scene needs the posetransformer arch")


class PoseTransformer(APR):
    arch = "posetransformer"

    def __init__(self, backbone: str = "small", scenes: Sequence[str] = ("scene",), pretrained: bool = True,
                 head_hidden: int = 256, dim: int = 128, layers: int = 2, heads: int = 4,
                 max_tokens: int = 64):
        super().__init__(backbone, scenes, pretrained, head_hidden)
        self.dim, self.layers, self.num_heads, self.max_tokens = dim, layers, heads, max_tokens
        self.project = nn.Conv2d(self.backbone.out_channels, dim, 1)
        self.position_embedding = nn.Parameter(torch.randn(1, max_tokens, dim) * 0.02)
        self.queries = nn.Parameter(torch.randn(1, 2, dim) * 0.02)  # [position, orientation]
        layer = nn.TransformerEncoderLayer(dim, heads, dim * 2, dropout=0.1, batch_first=True,
                                           norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(dim)
        for name in scenes:
            self.heads[name] = PoseHead(dim, head_hidden)

    def config(self):
        return {**super().config(), "dim": self.dim, "layers": self.layers, "heads": self.num_heads,
                "max_tokens": self.max_tokens}

    def features(self, images):
        tokens = self.project(self.backbone(images)).flatten(2).transpose(1, 2)  # B, HW, dim
        if tokens.shape[1] > self.max_tokens:
            raise ValueError(f"{tokens.shape[1]} feature tokens exceed max_tokens={self.max_tokens}")
        tokens = tokens + self.position_embedding[:, : tokens.shape[1]]
        x = torch.cat([self.queries.expand(tokens.shape[0], -1, -1), tokens], dim=1)
        x = self.norm(self.encoder(x))
        return x[:, 0], x[:, 1]

    def add_scene(self, name: str, init_from: str | None = None) -> None:
        """A new scene gets its own head (a copy of ``init_from``'s as a warm start, else fresh)."""
        if name in self.heads:
            raise ValueError(f"scene {name!r} already has a head")
        head = copy.deepcopy(self.heads[init_from]) if init_from else PoseHead(self.dim, self.head_hidden)
        self.heads[name] = head.to(self.queries.device)


ARCHS = {"posenet": PoseNet, "posetransformer": PoseTransformer}


def build_model(arch: str, **conf: Any) -> APR:
    """Build from a manifest's model config (``APR.config()``); extra keys are the arch's options."""
    if arch not in ARCHS:
        raise ValueError(f"unknown arch {arch!r}; choose one of {sorted(ARCHS)}")
    return ARCHS[arch](**conf)


def normalize_quaternion(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternion on the w >= 0 hemisphere, the form the client reports."""
    q = F.normalize(q, dim=-1)
    return torch.where(q[..., :1] < 0, -q, q)


class InferenceModel(nn.Module):
    """One scene's (t, unit q) from preprocessed images; what is exported to ONNX and run by clients."""

    def __init__(self, model: APR, scene: str | None = None):
        super().__init__()
        self.model = model
        self.scene = scene if scene is not None else model.scenes[0]

    def forward(self, images: torch.Tensor):
        t, q = self.model(images, self.scene)
        return t, normalize_quaternion(q)
