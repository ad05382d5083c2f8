"""Dynamic voxelization (FSD Sec. 3.1, following the dynamic voxel feature encoder of MVF / SST).

Every in-range point belongs to exactly one voxel, there is no per-voxel point cap and no voxel cap.
A point is in range iff ``min <= p < max`` on every axis; its voxel index is ``floor((p - min) / size)``
computed in float64 (so float32 and float64 inputs agree). Voxels are ordered by the int64 key
``(batch, ix, iy, iz)`` lexicographically, so the output is deterministic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from fsd.ops.segment import unique_ids


@dataclass(frozen=True)
class Voxelization:
    """Result of dynamic voxelization.

    point_to_voxel: [N] int64 voxel id per point, -1 for points outside the range;
    voxel_coords: [V, 4] int64 columns (batch, ix, iy, iz), sorted lexicographically;
    num_voxels: V; in_range_mask: [N] bool; num_dropped: points outside the range;
    grid_size: (nx, ny, nz) voxels per axis.
    """

    point_to_voxel: Tensor
    voxel_coords: Tensor
    num_voxels: int
    in_range_mask: Tensor
    num_dropped: int
    grid_size: tuple[int, int, int]


def grid_size_of(
    voxel_size: tuple[float, float, float], pc_range: tuple[float, float, float, float, float, float]
) -> tuple[int, int, int]:
    """Voxels per axis (nx, ny, nz): ceil(extent / size), tolerant to float round-off of exact multiples."""
    sizes = []
    for axis in range(3):
        ratio = (pc_range[axis + 3] - pc_range[axis]) / voxel_size[axis]
        nearest = round(ratio)
        sizes.append(int(nearest) if abs(ratio - nearest) < 1e-6 else int(math.ceil(ratio)))
    if min(sizes) <= 0:
        raise ValueError(f"empty grid: pc_range={pc_range}, voxel_size={voxel_size}")
    return sizes[0], sizes[1], sizes[2]


def voxelize(
    xyz: Tensor,
    batch_idx: Tensor,
    voxel_size: tuple[float, float, float],
    pc_range: tuple[float, float, float, float, float, float],
) -> Voxelization:
    """Dynamic voxelization of a batch of points.

    xyz: [N, 3] float metres; batch_idx: [N] int64 >= 0; voxel_size (dx, dy, dz) metres;
    pc_range (xmin, ymin, zmin, xmax, ymax, zmax) metres. Host syncs: the voxel count and num_dropped.
    """
    grid = grid_size_of(voxel_size, pc_range)
    device = xyz.device
    lo = torch.tensor(pc_range[:3], dtype=torch.float64, device=device)  # [3]
    hi = torch.tensor(pc_range[3:], dtype=torch.float64, device=device)  # [3]
    size = torch.tensor(voxel_size, dtype=torch.float64, device=device)  # [3]
    grid_t = torch.tensor(grid, dtype=torch.int64, device=device)  # [3]
    p = xyz[:, :3].to(torch.float64)  # [N, 3]
    in_range = ((p >= lo) & (p < hi)).all(dim=1)  # [N]
    idx = torch.floor((p - lo) / size).to(torch.int64)  # [N, 3]
    idx = torch.minimum(idx.clamp_(min=0), grid_t - 1)  # round-off guard for p just below max
    batch_idx = batch_idx.to(torch.int64)
    key = ((batch_idx * grid[0] + idx[:, 0]) * grid[1] + idx[:, 1]) * grid[2] + idx[:, 2]  # [N]
    inverse, num_voxels, uniq = unique_ids(key[in_range])
    point_to_voxel = torch.full((xyz.shape[0],), -1, dtype=torch.int64, device=device)  # [N]
    point_to_voxel[in_range] = inverse
    iz = uniq % grid[2]
    rest = uniq // grid[2]
    iy = rest % grid[1]
    rest = rest // grid[1]
    ix = rest % grid[0]
    batch = rest // grid[0]
    voxel_coords = torch.stack([batch, ix, iy, iz], dim=1)  # [V, 4]
    num_dropped = int(xyz.shape[0] - int(in_range.sum()))
    return Voxelization(point_to_voxel, voxel_coords, num_voxels, in_range, num_dropped, grid)


def voxel_centers(
    voxel_coords: Tensor,
    voxel_size: tuple[float, float, float],
    pc_range: tuple[float, float, float, float, float, float],
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Geometric centres of voxels. voxel_coords: [V, 4] int64 (batch, ix, iy, iz); returns [V, 3] metres."""
    lo = torch.tensor(pc_range[:3], dtype=torch.float64, device=voxel_coords.device)  # [3]
    size = torch.tensor(voxel_size, dtype=torch.float64, device=voxel_coords.device)  # [3]
    return (lo + (voxel_coords[:, 1:4].to(torch.float64) + 0.5) * size).to(dtype)  # [V, 3]
