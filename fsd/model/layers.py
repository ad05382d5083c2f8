"""Small building blocks: Linear + Norm + Activation stacks."""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, cast

import torch
from torch import Tensor, nn

Norm = Literal["ln", "bn"]


def accumulate_mm(out: Tensor, x: Tensor, w_t: Tensor, beta: float = 1.0) -> Tensor:
    """out = beta * out + x @ w_t, in place: out must be a fresh tensor that no backward needs (a gather, a
    sum, a product). Saves the full copy of `out` an out-of-place addmm makes. In-place ops are not autocast,
    so under autocast the operands take out's dtype (what the out-of-place addmm would have computed in)."""
    if x.dtype != out.dtype:
        x = x.to(out.dtype)
    if w_t.dtype != out.dtype:
        w_t = w_t.to(out.dtype)
    return out.addmm_(x, w_t, beta=beta)


def linear_of_concat(
    linear: nn.Linear | Tensor, parts: list[tuple[Tensor, Tensor | None]], bias: Tensor | None = None
) -> Tensor:
    """linear(cat([x if ids is None else x[ids] for x, ids in parts], dim=1)) without the concatenation.

    W [a; b[ids]] = W_a a + (W_b b)[ids]: a part given at group level with its broadcast index is multiplied
    before it is broadcast, so dynamic broadcast + linear costs [G, C] work instead of [N, C].
    `linear` is an nn.Linear or a weight [C_out, C_in] (then `bias` is added when given).
    """
    if isinstance(linear, nn.Linear):
        weight, bias = linear.weight, linear.bias
    else:
        weight = linear
    x0, ids0 = parts[0]
    return rows_of_concat(weight, parts, bias)(0, len(x0) if ids0 is None else len(ids0))


def rows_of_concat(
    weight: Tensor, parts: list[tuple[Tensor, Tensor | None]], bias: Tensor | None = None
) -> Callable[[int, int], Tensor]:
    """rows(s, e) = linear_of_concat(weight, parts, bias)[s:e], with the group-level products computed once.

    Broadcast parts are multiplied at group level (the bias joins there, a [G, C] add) and gathered; the
    point-level parts are accumulated into that by addmm, so no extra [N, C] pass is made. Chunked inference
    calls rows() per chunk, so a chunk's activations stay in cache.
    """
    if not parts:
        raise ValueError("linear_of_concat needs at least one part")
    group_terms: list[tuple[Tensor, Tensor]] = []
    point_terms: list[tuple[Tensor, Tensor]] = []
    start = 0
    for x, ids in parts:
        # a contiguous copy of the column slice: a strided [C_out, c] slice runs the product about 2x slower
        w = weight[:, start : start + x.shape[1]].contiguous()
        start += x.shape[1]
        if ids is None:
            point_terms.append((x, w))
        else:
            y = x @ w.T
            if bias is not None:
                y, bias = y + bias, None
            group_terms.append((y, ids))
    if start != weight.shape[1]:
        raise ValueError(f"parts have {start} channels, the layer expects {weight.shape[1]}")
    final_bias = bias

    def rows(s: int, e: int) -> Tensor:
        out = None
        for y, ids in group_terms:
            g = y.index_select(0, ids[s:e])
            out = g if out is None else out + g
        for x, w in point_terms:
            if out is None:
                out = x[s:e] @ w.T if final_bias is None else torch.addmm(final_bias, x[s:e], w.T)
            else:
                out = accumulate_mm(out, x[s:e], w.T)  # out is a fresh gather or sum
        assert out is not None  # parts is non-empty (checked above)
        return out

    return rows


class LinNormAct(nn.Sequential):
    """Linear (no bias) -> norm -> activation, the `LinNormAct` of the SIR equations.

    norm="ln" is LayerNorm (SIR, as the paper); norm="bn" is BatchNorm1d (the official code's voxel encoder
    and segmentation head). In eval mode a BatchNorm is folded into the linear layer (`fused()`), so the
    per-point layers cost one matrix product and an activation.
    """

    def __init__(self, in_channels: int, out_channels: int, act: str = "relu", norm: Norm = "ln") -> None:
        if norm == "bn":
            norm_layer: nn.Module = nn.BatchNorm1d(out_channels, eps=1e-3, momentum=0.01)
        elif norm == "ln":
            norm_layer = nn.LayerNorm(out_channels)
        else:
            raise ValueError(f"norm must be 'ln' or 'bn', got {norm!r}")
        super().__init__(
            nn.Linear(in_channels, out_channels, bias=False),
            norm_layer,
            nn.GELU() if act == "gelu" else nn.ReLU(inplace=True),
        )
        self.out_channels = out_channels

    def fused(self) -> tuple[Tensor, Tensor | None, bool]:
        """(weight [C_out, C_in], bias [C_out] or None, norm_folded): the BatchNorm folded in eval mode."""
        linear, norm = cast(nn.Linear, self[0]), self[1]
        if isinstance(norm, nn.BatchNorm1d) and not self.training:
            mean, var = norm.running_mean, norm.running_var
            assert mean is not None and var is not None  # built with track_running_stats=True
            scale = norm.weight * torch.rsqrt(var + norm.eps)  # [C_out]
            return linear.weight * scale[:, None], norm.bias - mean * scale, True
        return linear.weight, None, False

    def finish(self, y: Tensor, norm_folded: bool) -> Tensor:
        """Norm (unless folded) and activation of a pre-activation y [N, C_out]."""
        return self[2](y if norm_folded else self[1](y))

    def forward(self, x: Tensor) -> Tensor:
        weight, bias, folded = self.fused()
        y = x @ weight.T if bias is None else torch.addmm(bias, x, weight.T)
        return self.finish(y, folded)

    def forward_parts(self, parts: list[tuple[Tensor, Tensor | None]]) -> Tensor:
        """The layer applied to the concatenation of parts (see linear_of_concat), without building it."""
        weight, bias, folded = self.fused()
        return self.finish(linear_of_concat(weight, parts, bias), folded)


class MLP(nn.Sequential):
    """A stack of LinNormAct layers with a typed `out_channels` (the last width, or the input width if empty)."""

    def __init__(
        self, in_channels: int, hidden: tuple[int, ...], act: str = "relu", norm: Norm = "ln"
    ) -> None:
        layers = []
        width = in_channels
        for h in hidden:
            layers.append(LinNormAct(width, h, act, norm))
            width = h
        super().__init__(*layers)
        self.out_channels: int = width

    def __getitem__(self, idx):
        """A layer, or a plain nn.Sequential of a slice of layers (nn.Sequential would call our __init__)."""
        if isinstance(idx, slice):
            return nn.Sequential(*list(self._modules.values())[idx])
        return super().__getitem__(idx)


def mlp(in_channels: int, hidden: tuple[int, ...], act: str = "relu", norm: Norm = "ln") -> MLP:
    """A stack of LinNormAct layers (an MLP; state_dict keys `0.`, `1.`, ... as an nn.Sequential)."""
    return MLP(in_channels, hidden, act, norm)
