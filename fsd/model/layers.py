"""Small building blocks: Linear + Norm + Activation stacks."""

from __future__ import annotations

from torch import Tensor, nn


def linear_of_concat(linear: nn.Linear, parts: list[tuple[Tensor, Tensor | None]]) -> Tensor:
    """linear(cat([x if ids is None else x[ids] for x, ids in parts], dim=1)) without the concatenation.

    W [a; b[ids]] = W_a a + (W_b b)[ids]: a part given at group level with its broadcast index is multiplied
    before it is broadcast, so dynamic broadcast + linear costs [G, C] work instead of [N, C].
    """
    out = None
    start = 0
    for x, ids in parts:
        y = x @ linear.weight[:, start : start + x.shape[1]].T  # [G or N, C_out]
        start += x.shape[1]
        if ids is not None:
            y = y.index_select(0, ids)  # [N, C_out]
        out = y if out is None else out + y
    if start != linear.in_features:
        raise ValueError(f"parts have {start} channels, the layer expects {linear.in_features}")
    return out if linear.bias is None else out + linear.bias


class LinNormAct(nn.Sequential):
    """Linear (no bias) -> LayerNorm -> activation, the `LinNormAct` of the SIR equations."""

    def __init__(self, in_channels: int, out_channels: int, act: str = "relu") -> None:
        super().__init__(
            nn.Linear(in_channels, out_channels, bias=False),
            nn.LayerNorm(out_channels),
            nn.GELU() if act == "gelu" else nn.ReLU(inplace=True),
        )
        self.out_channels = out_channels

    def forward_parts(self, parts: list[tuple[Tensor, Tensor | None]]) -> Tensor:
        """The layer applied to the concatenation of parts (see linear_of_concat), without building it."""
        return self[2](self[1](linear_of_concat(self[0], parts)))


def mlp(in_channels: int, hidden: tuple[int, ...], act: str = "relu") -> nn.Sequential:
    """A stack of LinNormAct layers; `.out_channels` is the last width (or the input width if empty)."""
    layers = []
    width = in_channels
    for h in hidden:
        layers.append(LinNormAct(width, h, act))
        width = h
    seq = nn.Sequential(*layers)
    seq.out_channels = width
    return seq
