"""Box head (FSD Sec. 3.3): ONE prediction per group from its pooled features.

Outputs class logits [G, K] (every group is scored for every class) and a regression [G, 8]:
centre offset from the group centre (3), log size (3), sin and cos of twice the yaw (2).

The heading is regressed modulo pi: vehicles on a road point either way along it, so sin/cos of the yaw itself
have bimodal targets whose L1 optimum is a meaningless average (a first training run learned a constant yaw).
Twice the yaw makes both directions one target; boxes are symmetric, so IoU and centre metrics are unaffected.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from fsd.model.layers import mlp


def encode_box(boxes: Tensor, base: Tensor) -> Tensor:
    """Regression target [G, 8] of boxes [G, 7] relative to base points [G, 3]."""
    return torch.cat(
        [
            boxes[:, :3] - base,
            torch.log(boxes[:, 3:6].clamp_min(1e-3)),
            torch.sin(2 * boxes[:, 6:7]),
            torch.cos(2 * boxes[:, 6:7]),
        ],
        dim=1,
    )


def decode_box(reg: Tensor, base: Tensor) -> Tensor:
    """Boxes [G, 7] from regression [G, 8] and base points [G, 3]."""
    size = torch.exp(reg[:, 3:6].clamp(max=4.0))  # [G, 3], sizes up to e^4 m
    yaw = 0.5 * torch.atan2(reg[:, 6], reg[:, 7])[:, None]  # in [-pi/2, pi/2]
    return torch.cat([base + reg[:, :3], size, yaw], dim=1)


class BoxHead(nn.Module):
    """MLP over group features -> class logits [G, K], regression [G, 8]."""

    def __init__(self, in_channels: int, hidden: int, num_classes: int) -> None:
        super().__init__()
        self.shared = mlp(in_channels, (hidden, hidden))
        self.cls = nn.Sequential(mlp(hidden, (hidden // 2,)), nn.Linear(hidden // 2, num_classes))
        self.reg = nn.Sequential(mlp(hidden, (hidden // 2,)), nn.Linear(hidden // 2, 8))
        nn.init.constant_(self.cls[-1].bias, -math.log((1 - 0.01) / 0.01))

    def forward(self, group_feats: Tensor) -> tuple[Tensor, Tensor]:
        h = self.shared(group_feats)  # [G, H]
        return self.cls(h), self.reg(h)  # [G, K], [G, 8]
