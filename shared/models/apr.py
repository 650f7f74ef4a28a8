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

from shared.models.backbones import build_backbone, merge_conf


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
        """position_feature, orientation_feature: [B, dim] -> t: [B, 3] metric world camera centre (m),
        q: [B, 4] raw (unnormalised) camera-to-world quaternion, wxyz."""
        t = self.position_mean + self.position_scale * self.position(position_feature)
        return t, self.orientation(orientation_feature)


class APR(nn.Module):
    """Shared interface: ``forward(images, scene)`` -> (t [B,3] metric, q [B,4] raw wxyz).

    A model is built from a conf dict merged over the class's ``default_conf`` (LightGlue's habit);
    ``config()`` is that conf as recorded in the checkpoint manifest, so a model rebuilds from it."""

    arch: str = ""
    default_conf: dict[str, Any] = {
        "backbone": "small",    # feature extractor, a key of shared.models.backbones.BACKBONES
        "scenes": ("scene",),   # one regression head per scene name (posenet: exactly one)
        "pretrained": True,     # ImageNet weights when the backbone has them installed (never downloaded);
                                # not recorded in the manifest: a checkpoint brings its own weights
        "head_hidden": 256,     # hidden width of each head's two MLPs (position, orientation)
    }

    def __init__(self, conf: dict[str, Any] | None = None, **kwargs: Any):
        super().__init__()
        conf = merge_conf(self, conf, kwargs)
        if not conf["scenes"]:
            raise ValueError("a model needs at least one scene")
        conf["scenes"] = list(conf["scenes"])
        self.conf = conf
        self.backbone = build_backbone(conf["backbone"], conf["pretrained"])
        self.heads = nn.ModuleDict()

    @property
    def scenes(self) -> list[str]:
        return list(self.heads.keys())

    def config(self) -> dict[str, Any]:
        """Constructor arguments, recorded in the checkpoint manifest to rebuild the model."""
        return {"arch": self.arch, **{k: v for k, v in self.conf.items() if k != "pretrained"},
                "scenes": self.scenes}

    def features(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """images: [B, 3, H, W] (as in forward) -> (position feature, orientation feature), each [B, dim]."""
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
        """images: [B, 3, H, W] float32 RGB normalised by shared.preprocess; scene: one name for the batch,
        a name per sample, or None for a one-head model
        -> t: [B, 3] camera centre in world coordinates (m), q: [B, 4] raw camera-to-world quaternion, wxyz
        (unnormalised; see normalize_quaternion)."""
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
    """Global-pooled backbone features -> dropout -> one PoseHead. One scene."""

    arch = "posenet"
    default_conf = {**APR.default_conf}  # nothing of its own: backbone, scenes, pretrained, head_hidden

    def __init__(self, conf: dict[str, Any] | None = None, **kwargs: Any):
        super().__init__(conf, **kwargs)
        if len(self.conf["scenes"]) != 1:
            raise ValueError("posenet regresses one scene; use posetransformer for several")
        self.dropout = nn.Dropout(0.1)
        self.heads[self.conf["scenes"][0]] = PoseHead(self.backbone.out_channels, self.conf["head_hidden"])

    def features(self, images):
        """images: [B, 3, H, W] -> (f, f), f: [B, C] pooled backbone features (C = backbone.out_channels)."""
        f = self.dropout(F.adaptive_avg_pool2d(self.backbone(images), 1).flatten(1))
        return f, f

    def add_scene(self, name: str) -> None:
        raise ValueError("posenet has one regression head; a new scene needs the posetransformer arch")


class PoseTransformer(APR):
    """Backbone tokens + two learned query tokens -> transformer encoder -> one PoseHead per scene."""

    arch = "posetransformer"
    default_conf = {
        **APR.default_conf,
        "dim": 128,         # token width after the 1x1 projection of the backbone's feature map
        "layers": 2,        # pre-norm transformer encoder layers
        "heads": 4,         # attention heads per layer (not the scenes' regression heads)
        "max_tokens": 64,   # learned position embeddings; the feature map's h*w must not exceed it
                            # (5x4 = 20 tokens at 160x120)
    }

    def __init__(self, conf: dict[str, Any] | None = None, **kwargs: Any):
        super().__init__(conf, **kwargs)
        dim, max_tokens = self.conf["dim"], self.conf["max_tokens"]
        self.project = nn.Conv2d(self.backbone.out_channels, dim, 1)
        self.position_embedding = nn.Parameter(torch.randn(1, max_tokens, dim) * 0.02)
        self.queries = nn.Parameter(torch.randn(1, 2, dim) * 0.02)  # [position, orientation]
        layer = nn.TransformerEncoderLayer(dim, self.conf["heads"], dim * 2, dropout=0.1, batch_first=True,
                                           norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, self.conf["layers"], enable_nested_tensor=False)
        self.norm = nn.LayerNorm(dim)
        for name in self.conf["scenes"]:
            self.heads[name] = PoseHead(dim, self.conf["head_hidden"])

    def features(self, images):
        """images: [B, 3, H, W] -> (position token, orientation token), each [B, dim]."""
        tokens = self.project(self.backbone(images)).flatten(2).transpose(1, 2)  # B, HW, dim
        if tokens.shape[1] > self.conf["max_tokens"]:
            raise ValueError(f"{tokens.shape[1]} feature tokens exceed max_tokens={self.conf['max_tokens']}")
        tokens = tokens + self.position_embedding[:, : tokens.shape[1]]
        x = torch.cat([self.queries.expand(tokens.shape[0], -1, -1), tokens], dim=1)
        x = self.norm(self.encoder(x))
        return x[:, 0], x[:, 1]

    def add_scene(self, name: str, init_from: str | None = None) -> None:
        """A new scene gets its own head (a copy of ``init_from``'s as a warm start, else fresh)."""
        if name in self.heads:
            raise ValueError(f"scene {name!r} already has a head")
        head = (copy.deepcopy(self.heads[init_from]) if init_from
                else PoseHead(self.conf["dim"], self.conf["head_hidden"]))
        self.heads[name] = head.to(self.queries.device)


ARCHS = {"posenet": PoseNet, "posetransformer": PoseTransformer}


def build_model(arch: str, **conf: Any) -> APR:
    """Build from a manifest's model config (``APR.config()``); other keys are the arch's ``default_conf``."""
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
        """images: [B, 3, H, W] float32 RGB normalised by shared.preprocess -> t: [B, 3] camera centre (m),
        q: [B, 4] unit camera-to-world quaternion, wxyz, w >= 0 (what the ONNX graph outputs)."""
        t, q = self.model(images, self.scene)
        return t, normalize_quaternion(q)
