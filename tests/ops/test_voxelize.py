"""Dynamic voxelization against a Python dict oracle."""

from __future__ import annotations

import math

import pytest
import torch

from fsd.ops.voxelize import grid_size_of, voxel_centers, voxelize

VOXEL = (0.4, 0.5, 1.0)
RANGE = (-4.0, -3.0, -2.0, 4.0, 3.0, 2.0)


def _oracle(xyz, batch, voxel_size, pc_range):
    keys = {}
    assignment = []
    for p, b in zip(xyz.tolist(), batch.tolist(), strict=True):
        inside = all(pc_range[a] <= p[a] < pc_range[a + 3] for a in range(3))
        if not inside:
            assignment.append(None)
            continue
        key = (b,) + tuple(math.floor((p[a] - pc_range[a]) / voxel_size[a]) for a in range(3))
        keys.setdefault(key, len(keys))
        assignment.append(key)
    return assignment, sorted(keys)


@pytest.mark.parametrize("n", [0, 1, 500])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_matches_dict_oracle(n, dtype):
    g = torch.Generator().manual_seed(n)
    xyz = (torch.rand(n, 3, generator=g, dtype=torch.float64) * 12 - 6).to(dtype)  # some out of range
    batch = torch.randint(0, 3, (n,), generator=g)
    vox = voxelize(xyz, batch, VOXEL, RANGE)
    assignment, sorted_keys = _oracle(xyz.to(torch.float64), batch, VOXEL, RANGE)
    assert vox.grid_size == (20, 12, 4)
    assert vox.num_voxels == len(sorted_keys) == vox.voxel_coords.shape[0]
    assert [tuple(r) for r in vox.voxel_coords.tolist()] == sorted_keys
    expected_mask = [a is not None for a in assignment]
    assert vox.in_range_mask.tolist() == expected_mask
    assert vox.num_dropped == expected_mask.count(False)
    for i, key in enumerate(assignment):
        if key is None:
            assert vox.point_to_voxel[i] == -1
        else:
            assert tuple(vox.voxel_coords[vox.point_to_voxel[i]].tolist()) == key


def test_range_boundaries_and_batch_separation():
    xyz = torch.tensor(
        [[-4.0, -3.0, -2.0], [4.0, 0.0, 0.0], [3.9999, 2.9999, 1.9999], [0.1, 0.1, 0.1], [0.1, 0.1, 0.1]],
        dtype=torch.float32,
    )
    batch = torch.tensor([0, 0, 0, 0, 1])
    vox = voxelize(xyz, batch, VOXEL, RANGE)
    assert vox.in_range_mask.tolist() == [True, False, True, True, True]  # max is exclusive
    assert vox.num_dropped == 1
    assert vox.voxel_coords[vox.point_to_voxel[0]].tolist() == [0, 0, 0, 0]
    assert vox.voxel_coords[vox.point_to_voxel[2]].tolist() == [0, 19, 11, 3]
    assert vox.point_to_voxel[3] != vox.point_to_voxel[4]  # same place, different samples
    assert vox.num_voxels == 4


def test_centers_and_grid_size():
    coords = torch.tensor([[0, 0, 0, 0], [1, 19, 11, 3]])
    centers = voxel_centers(coords, VOXEL, RANGE)
    torch.testing.assert_close(centers, torch.tensor([[-3.8, -2.75, -1.5], [3.8, 2.75, 1.5]]))
    assert centers.dtype == torch.float32
    assert grid_size_of((0.32, 0.32, 6.0), (-74.88, -74.88, -2, 74.88, 74.88, 4)) == (468, 468, 1)
    assert grid_size_of((0.3, 0.3, 1.0), (0, 0, 0, 1.0, 1.0, 1.0)) == (4, 4, 1)


def test_points_fall_inside_their_voxel():
    g = torch.Generator().manual_seed(1)
    xyz = torch.rand(2000, 3, generator=g) * torch.tensor([8.0, 6.0, 4.0]) - torch.tensor([4.0, 3.0, 2.0])
    vox = voxelize(xyz, torch.zeros(2000, dtype=torch.int64), VOXEL, RANGE)
    centers = voxel_centers(vox.voxel_coords, VOXEL, RANGE)
    off = (xyz - centers[vox.point_to_voxel]).abs()
    assert bool((off <= torch.tensor(VOXEL) / 2 + 1e-5).all())
