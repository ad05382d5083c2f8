"""Dynamic voxel feature encoder (FSD Sec. 3.1; DynamicVFE): point MLPs with max pooling per voxel."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from fsd.model.layers import LinNormAct
from fsd.ops.segment import broadcast, segment_max, segment_mean


class DynamicVoxelEncoder(nn.Module):
    """Per-point features -> voxel features [V, C] with no cap on points per voxel.

    Point input: raw channels (xyz scaled, intensity), offset to the voxel's point mean (3) and offset
    to the voxel's geometric centre (3). Each layer is LinNormAct then max pooling; every layer but the
    last concatenates the pooled feature back to its points.
    """

    def __init__(self, in_channels: int, channels: tuple[int, ...], xyz_scale: float = 0.02) -> None:
        super().__init__()
        self.xyz_scale = xyz_scale
        layers = []
        width = in_channels + 6
        for i, c in enumerate(channels):
            layers.append(LinNormAct(width, c))
            width = c * 2 if i < len(channels) - 1 else c
        self.layers = nn.ModuleList(layers)
        self.out_channels = channels[-1]

    def forward(
        self, points: Tensor, point_to_voxel: Tensor, voxel_centers: Tensor, num_voxels: int
    ) -> Tensor:
        """points [N, F] (in range), point_to_voxel [N] int64, voxel_centers [V, 3] -> [V, C]."""
        xyz = points[:, :3]
        mean = segment_mean(xyz, point_to_voxel, num_voxels)  # [V, 3]
        feats = torch.cat(
            [
                xyz * self.xyz_scale,
                points[:, 3:],
                xyz - broadcast(mean, point_to_voxel),
                xyz - broadcast(voxel_centers, point_to_voxel),
            ],
            dim=1,
        )  # [N, F + 6]
        voxel_feats = feats.new_zeros(num_voxels, self.out_channels)
        for i, layer in enumerate(self.layers):
            h = layer(feats)  # [N, C]
            voxel_feats = segment_max(h, point_to_voxel, num_voxels)  # [V, C]
            if i < len(self.layers) - 1:
                feats = torch.cat([h, broadcast(voxel_feats, point_to_voxel)], dim=1)  # [N, 2C]
        return voxel_feats
