"""Dynamic voxel feature encoder (FSD Sec. 3.1; DynamicVFE): point MLPs with max pooling per voxel."""

from __future__ import annotations

from typing import cast

import torch
from torch import Tensor, nn

from fsd.model.layers import LinNormAct, Norm, accumulate_mm, linear_of_concat
from fsd.ops.segment import segment_max, segment_mean


def _segment_max_of_product(
    x: Tensor, w_t: Tensor, ids: Tensor, num_segments: int, chunk: int = 8192
) -> Tensor:
    """segment_max(x @ w_t, ids, num_segments) without the [N, C] product: chunks of rows are multiplied and
    max-pooled while in cache (a max is exact, so the result is the same). Inference only (no backward)."""
    out: Tensor | None = None  # [S, C], in the product's dtype (bf16 under autocast)
    for s in range(0, len(x), chunk):
        y = x[s : s + chunk] @ w_t  # [n, C]
        if out is None:
            out = y.new_full((num_segments, y.shape[1]), float("-inf"))
        out.scatter_reduce_(0, ids[s : s + chunk, None].expand(-1, y.shape[1]), y, reduce="amax")
    if out is None:
        return (x[:0] @ w_t).new_zeros(num_segments, w_t.shape[1])
    return out.masked_fill_(out == float("-inf"), 0.0)  # empty segments: 0, as segment_max


class DynamicVoxelEncoder(nn.Module):
    """Per-point features -> voxel features [V, C] with no cap on points per voxel.

    Point input: raw channels (xyz scaled, intensity), offset to the voxel's point mean (3) and offset
    to the voxel's geometric centre (3). Each layer is LinNormAct then max pooling; every layer but the
    last concatenates the pooled feature back to its points.
    """

    def __init__(
        self, in_channels: int, channels: tuple[int, ...], xyz_scale: float = 0.02, norm: Norm = "ln"
    ) -> None:
        super().__init__()
        self.xyz_scale = xyz_scale
        layers = []
        width = in_channels + 6
        for i, c in enumerate(channels):
            layers.append(LinNormAct(width, c, norm=norm))
            width = c * 2 if i < len(channels) - 1 else c
        self.layers = nn.ModuleList(layers)
        self.out_channels = channels[-1]

    def forward(
        self, points: Tensor, point_to_voxel: Tensor, voxel_centers: Tensor, num_voxels: int
    ) -> Tensor:
        """points [N, F] (in range), point_to_voxel [N] int64, voxel_centers [V, 3] -> [V, C]."""
        xyz = points[:, :3]
        mean = segment_mean(xyz, point_to_voxel, num_voxels)  # [V, 3]
        # layer 0 on [xyz * s, extras, xyz - mean[I], xyz - centre[I]] without building that [N, F + 6] input:
        # the voxel-level terms are multiplied per voxel, then broadcast (same result as the concatenation)
        first = cast(LinNormAct, self.layers[0])
        w, bias, folded = first.fused()  # [C, F + 6], BatchNorm folded in eval mode
        f = points.shape[1]
        w_mean, w_centre = w[:, f : f + 3], w[:, f + 3 : f + 6]
        voxel_term = mean @ w_mean.T + voxel_centers.to(mean.dtype) @ w_centre.T  # [V, C]
        if bias is not None:
            voxel_term = voxel_term - bias
        w_point = torch.cat([self.xyz_scale * w[:, :3] + w_mean + w_centre, w[:, 3:f]], dim=1)  # [C, F]
        # h = points @ w_point.T - voxel_term[I] in one gather and one addmm
        h = accumulate_mm(voxel_term.index_select(0, point_to_voxel), points, w_point.T, beta=-1.0)
        h = first.finish(h, folded)  # norm (unless folded), activation
        voxel_feats = segment_max(h, point_to_voxel, num_voxels)  # [V, C]
        for i, module in enumerate(self.layers[1:], start=2):
            layer = cast(LinNormAct, module)
            parts: list[tuple[Tensor, Tensor | None]] = [
                (h, None),
                (voxel_feats, point_to_voxel),
            ]  # [h, pooled[I]]
            if i == len(self.layers) and isinstance(layer[2], nn.ReLU) and not torch.is_grad_enabled():
                # inference, last layer: the max commutes with the monotone ReLU, so pool the pre-activations
                # and activate V rows instead of N (same values; training keeps the plain order). With the
                # BatchNorm folded the layer is affine, and its pooled part is constant within a voxel:
                # max_i(W_h h_i + W_p p_v + b) = max_i(W_h h_i) + W_p p_v + b, so it is never broadcast.
                weight, b, folded = layer.fused()
                if folded:
                    c = h.shape[1]
                    # contiguous column slices: a strided slice runs the [N, c] product about 2x slower
                    w_h, w_p = weight[:, :c].contiguous(), weight[:, c:].contiguous()
                    y = _segment_max_of_product(h, w_h.T, point_to_voxel, num_voxels)  # [V, C]
                    y = accumulate_mm(y if b is None else y.add_(b), voxel_feats, w_p.T)
                else:
                    y = layer[1](linear_of_concat(weight, parts, b))  # [N, C], norm per point
                    y = segment_max(y, point_to_voxel, num_voxels)  # [V, C]
                return layer[2](y)  # [V, C]
            h = layer.forward_parts(parts)  # [N, C]
            voxel_feats = segment_max(h, point_to_voxel, num_voxels)  # [V, C]
        return voxel_feats
