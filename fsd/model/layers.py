"""Small building blocks: Linear + Norm + Activation stacks."""

from __future__ import annotations

from torch import nn


class LinNormAct(nn.Sequential):
    """Linear (no bias) -> LayerNorm -> activation, the `LinNormAct` of the SIR equations."""

    def __init__(self, in_channels: int, out_channels: int, act: str = "relu") -> None:
        super().__init__(
            nn.Linear(in_channels, out_channels, bias=False),
            nn.LayerNorm(out_channels),
            nn.GELU() if act == "gelu" else nn.ReLU(inplace=True),
        )
        self.out_channels = out_channels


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
