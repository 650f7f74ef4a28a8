"""The learnable-weight pose loss (Kendall & Cipolla), as in the ConDo objective.

    L = |t - t*| e^(-s_t) + s_t + |q - q*/|q*|| e^(-s_r) + s_r

Positions are compared in the head's normalised units (centred, divided by the scene's scale), so s_t
means the same thing in a 5 m room and a 50 m street. The loss is averaged over the batch, which mixes
ground-truth and teacher-labelled samples (the paper's objective divides by |B_S| + |B_Delta|).
"""

from __future__ import annotations

import torch
from torch import nn


class PoseLoss(nn.Module):
    def __init__(self, s_t: float = 0.0, s_r: float = -3.0):
        super().__init__()
        self.s_t = nn.Parameter(torch.tensor(float(s_t)))
        self.s_r = nn.Parameter(torch.tensor(float(s_r)))

    def forward(self, t: torch.Tensor, q: torch.Tensor, t_true: torch.Tensor, q_true: torch.Tensor,
                position_scale: torch.Tensor | float = 1.0) -> tuple[torch.Tensor, dict[str, float]]:
        position = torch.linalg.vector_norm((t - t_true) / position_scale, dim=-1)
        q_true = q_true / torch.linalg.vector_norm(q_true, dim=-1, keepdim=True)
        orientation = torch.linalg.vector_norm(q - q_true, dim=-1)
        loss = position * torch.exp(-self.s_t) + self.s_t + orientation * torch.exp(-self.s_r) + self.s_r
        parts = {"position": position.mean().item(), "orientation": orientation.mean().item(),
                 "s_t": self.s_t.item(), "s_r": self.s_r.item()}
        return loss.mean(), parts
