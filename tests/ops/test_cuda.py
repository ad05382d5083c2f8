"""The ops on CUDA agree with their CPU results (auto-skipped without a CUDA device)."""

from __future__ import annotations

import math

import pytest
import torch

from fsd.ops.boxes import bev_iou, iou_3d, nms_bev, points_in_boxes_mask, points_in_boxes_pairs
from fsd.ops.ccl import connected_components
from fsd.ops.segment import segment_max, segment_mean, unique_ids
from fsd.ops.voxelize import voxelize

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
]


def _boxes(n: int, seed: int, spread: float) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xyz = torch.rand(n, 3, generator=g) * spread - spread / 2
    dims = torch.rand(n, 3, generator=g) * 4 + 0.3
    yaw = torch.rand(n, 1, generator=g) * 2 * math.pi - math.pi
    return torch.cat([xyz, dims, yaw], dim=1)


def test_segment_ops_cuda():
    g = torch.Generator().manual_seed(0)
    values = torch.randn(5000, 16, generator=g)
    ids = torch.randint(0, 300, (5000,), generator=g)
    grad = torch.randn(310, 16, generator=g)
    for fn in (segment_max, segment_mean):
        v_cpu = values.clone().requires_grad_()
        v_gpu = values.cuda().requires_grad_()
        out_cpu = fn(v_cpu, ids, 310)
        out_gpu = fn(v_gpu, ids.cuda(), 310)
        out_cpu.backward(grad)
        out_gpu.backward(grad.cuda())
        assert out_gpu.device.type == "cuda"
        torch.testing.assert_close(out_gpu.cpu(), out_cpu)
        torch.testing.assert_close(v_gpu.grad.cpu(), v_cpu.grad)
    inv_gpu, num_gpu, uniq_gpu = unique_ids(ids.cuda())
    inv_cpu, num_cpu, uniq_cpu = unique_ids(ids)
    assert (
        num_gpu == num_cpu and torch.equal(inv_gpu.cpu(), inv_cpu) and torch.equal(uniq_gpu.cpu(), uniq_cpu)
    )


def test_voxelize_cuda():
    g = torch.Generator().manual_seed(1)
    xyz = torch.rand(20000, 3, generator=g) * 100 - 50
    batch = torch.randint(0, 2, (20000,), generator=g)
    args = ((0.32, 0.32, 0.32), (-40.0, -40.0, -3.0, 40.0, 40.0, 5.0))
    cpu = voxelize(xyz, batch, *args)
    gpu = voxelize(xyz.cuda(), batch.cuda(), *args)
    assert gpu.num_voxels == cpu.num_voxels and gpu.num_dropped == cpu.num_dropped
    assert torch.equal(gpu.point_to_voxel.cpu(), cpu.point_to_voxel)
    assert torch.equal(gpu.voxel_coords.cpu(), cpu.voxel_coords)


def test_ccl_cuda_matches_scipy():
    g = torch.Generator().manual_seed(2)
    xy = torch.randn(20000, 2, generator=g) * 15
    group = torch.randint(0, 3, (20000,), generator=g)
    labels_cpu, num_cpu = connected_components(xy, group, 0.3, "scipy")
    labels_gpu, num_gpu = connected_components(xy.cuda(), group.cuda(), 0.3)  # auto -> torch on cuda
    assert labels_gpu.device.type == "cuda"
    assert num_gpu == num_cpu and torch.equal(labels_gpu.cpu(), labels_cpu)


def test_boxes_cuda():
    a = _boxes(300, 3, 20.0)
    b = _boxes(200, 4, 20.0)
    torch.testing.assert_close(bev_iou(a.cuda(), b.cuda()).cpu(), bev_iou(a, b), atol=1e-5, rtol=0)
    torch.testing.assert_close(iou_3d(a.cuda(), b.cuda()).cpu(), iou_3d(a, b), atol=1e-5, rtol=0)
    scores = torch.rand(300, generator=torch.Generator().manual_seed(5))
    assert torch.equal(nms_bev(a.cuda(), scores.cuda(), 0.2).cpu(), nms_bev(a, scores, 0.2))
    points = torch.rand(50000, 3, generator=torch.Generator().manual_seed(6)) * 24 - 12
    pb = torch.zeros(50000, dtype=torch.int64)
    bb = torch.zeros(300, dtype=torch.int64)
    p_cpu, b_cpu = points_in_boxes_pairs(points, pb, a, bb)
    p_gpu, b_gpu = points_in_boxes_pairs(points.cuda(), pb.cuda(), a.cuda(), bb.cuda())
    assert torch.equal(p_gpu.cpu(), p_cpu) and torch.equal(b_gpu.cpu(), b_cpu)
    assert torch.equal(
        points_in_boxes_mask(points[:2000].cuda(), a.cuda()).cpu(), points_in_boxes_mask(points[:2000], a)
    )
