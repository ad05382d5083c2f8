"""Box head (FSD Sec. 3.3): ONE prediction per group from its pooled features.

Outputs class logits [G, K] (every group is scored for every class) and a regression [G, 8]:
centre offset from the group centre (3), log size (3), sin and cos of twice the yaw (2).

The heading is regressed modulo pi: vehicles on a road point either way along it, so sin/cos of the yaw itself
have bimodal targets whose L1 optimum is a meaningless average (a first training run learned a constant yaw).
Twice the yaw makes both directions one target; boxes are symmetric, so IoU and centre metrics are unaffected.

The full heading (trackers and planners need it) comes from two more channels, a direction vector v: the
decoded yaw is the axis angle a or a + pi, whichever points along v. Its loss softplus(-v . (cos yaw, sin yaw))
has no bin boundary (unlike a two-bin direction classifier): it is the same whichever of a, a + pi the axis
regression returns, and where the network cannot tell the direction it leaves v near zero.
"""

from __future__ import annotations

import math
from typing import cast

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
    """Boxes [G, 7] from regression [G, 8] (heading modulo pi) or [G, 10] (full heading), base points [G, 3]."""
    size = torch.exp(reg[:, 3:6].clamp(max=4.0))  # [G, 3], sizes up to e^4 m
    yaw = 0.5 * torch.atan2(reg[:, 6], reg[:, 7])  # [G] in [-pi/2, pi/2]
    if reg.shape[1] >= 10:
        along = reg[:, 8] * torch.cos(yaw) + reg[:, 9] * torch.sin(yaw)  # [G]  v . axis
        yaw = torch.where(along < 0, yaw + torch.pi, yaw)
        yaw = torch.remainder(yaw + torch.pi, 2 * torch.pi) - torch.pi  # [-pi, pi)
    return torch.cat([base + reg[:, :3], size, yaw[:, None]], dim=1)


def direction_loss(reg: Tensor, yaw: Tensor) -> Tensor:
    """Summed softplus(-v . (cos yaw, sin yaw)) of direction channels reg[:, 8:10] against yaws [G]."""
    along = reg[:, 8] * torch.cos(yaw) + reg[:, 9] * torch.sin(yaw)  # [G]
    return torch.nn.functional.softplus(-along).sum()


class BoxHead(nn.Module):
    """MLP over group features -> class logits [G, K], regression [G, 8] (or [G, 10] with direction)."""

    def __init__(self, in_channels: int, hidden: int, num_classes: int, direction: bool = False) -> None:
        super().__init__()
        self.reg_channels = 10 if direction else 8
        self.shared = mlp(in_channels, (hidden, hidden))
        self.cls = nn.Sequential(mlp(hidden, (hidden // 2,)), nn.Linear(hidden // 2, num_classes))
        self.reg = nn.Sequential(mlp(hidden, (hidden // 2,)), nn.Linear(hidden // 2, self.reg_channels))
        nn.init.constant_(cast(nn.Linear, self.cls[-1]).bias, -math.log((1 - 0.01) / 0.01))

    def forward(self, group_feats: Tensor) -> tuple[Tensor, Tensor]:
        h = self.shared(group_feats)  # [G, H]
        return self.cls(h), self.reg(h)  # [G, K], [G, 8 or 10]
