"""Sparse Instance Recognition (FSD Sec. 3.3, Eq. 1-2): dynamic pooling and broadcast over groups.

    F'_l    = LinNormAct(CAT(F_l, X - p_avg(X', I)[I]))
    F_{l+1} = LinNormAct(CAT(F'_l, p_max(F'_l, I)[I]))

X are point coordinates, X' the voted centres, I the point-to-group index. Every layer returns the
points' new features and its group features [p_max(F'_l), p_max(F_{l+1})]; the layers' group features
are concatenated. `gate="multiplicative"` is the official code's variant: the relative offset passes a
small MLP whose output multiplies the input features instead of being concatenated.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor, nn

from fsd.model.layers import LinNormAct, mlp
from fsd.ops.segment import segment_max

#: A slice of a layer's input: rows x [P, C], or x [S, C] broadcast to P rows by an index [P] (layers.py).
Part = tuple[Tensor, Tensor | None]

#: How the relative geometry enters a SIR layer (the `SIRConfig.gate` variant).
Gate = Literal["concat", "multiplicative"]


class SIRLayer(nn.Module):
    """One SIR layer: point features [P, C_in] + relative geometry [P, R] -> [P, W], group feats [G, 2W]."""

    def __init__(self, in_channels: int, rel_channels: int, width: int, gate: Gate) -> None:
        super().__init__()
        self.gate = gate
        if gate == "concat":
            self.lin1 = LinNormAct(in_channels + rel_channels, width, act="gelu")
        else:
            self.rel_mlp = nn.Sequential(mlp(rel_channels, (16, 32), act="gelu"), LinNormAct(32, in_channels))
            self.lin1 = LinNormAct(in_channels, width, act="gelu")
        self.lin2 = LinNormAct(2 * width, width, act="gelu")
        self.out_channels = width
        self.group_channels = 2 * width

    def forward(
        self, feats: Tensor | list[Part], rel: Tensor, ids: Tensor, num_groups: int
    ) -> tuple[Tensor, Tensor]:
        """feats [P, C_in], or parts (x, broadcast index or None) whose concatenation is the input (layers.py)."""
        parts: list[Part] = [(feats, None)] if isinstance(feats, Tensor) else feats
        if self.gate == "concat":
            # F'_l = LNA(CAT(F_l, rel)) as one accumulated product per part: no [P, C_in + R] concatenation
            h1 = self.lin1.forward_parts(parts + [(rel, None)])  # [P, W]
        else:
            x = torch.cat([x if i is None else x.index_select(0, i) for x, i in parts], dim=1)  # [P, C_in]
            h1 = self.lin1(x * self.rel_mlp(rel))  # [P, W]
        g1 = segment_max(h1, ids, num_groups)  # [G, W]
        h2 = self.lin2.forward_parts([(h1, None), (g1, ids)])  # [P, W]  F_{l+1} = LNA(CAT(F'_l, p_max[I]))
        g2 = segment_max(h2, ids, num_groups)  # [G, W]
        return h2, torch.cat([g1, g2], dim=1)  # [P, W], [G, 2W]


class SIR(nn.Module):
    """A stack of SIR layers. Each layer sees the raw point channels plus the previous features."""

    def __init__(
        self,
        point_channels: int,
        feat_channels: int,
        rel_channels: int,
        width: int,
        num_layers: int,
        gate: Gate,
    ) -> None:
        super().__init__()
        layers = []
        in_ch = point_channels + feat_channels
        for _ in range(num_layers):
            layers.append(SIRLayer(in_ch, rel_channels, width, gate))
            in_ch = point_channels + width
        self.layers = nn.ModuleList(layers)
        self.out_channels = sum(layer.group_channels for layer in layers)
        self.point_out_channels = width

    def forward(
        self, point_raw: Tensor, feats: Tensor | list[Part], rel: Tensor, ids: Tensor, num_groups: int
    ) -> tuple[Tensor, Tensor]:
        """point_raw [P, R0], feats [P, C] (or its parts), rel [P, R], ids [P] -> point feats [P, W], group
        feats [G, L*2W]."""
        group_feats = []
        parts: list[Part] = [(feats, None)] if isinstance(feats, Tensor) else feats
        out = point_raw.new_zeros(len(point_raw), 0)
        for layer in self.layers:
            out, g = layer([(point_raw, None), *parts], rel, ids, num_groups)  # CAT(raw, F_l), never built
            parts = [(out, None)]
            group_feats.append(g)
        return out, torch.cat(group_feats, dim=1)
