"""Tests of the dense CenterPoint-style counterpart (fsd.model.dense): shapes, loss contract, gradients,
the heatmap / scatter / decode geometry against Python-loop oracles, and overfitting one frame."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from fsd.config import PRESETS
from fsd.model.dense import (
    DENSE_PRESETS,
    DenseConfig,
    DenseDetector,
    draw_heatmaps,
    gaussian_focal_loss,
    gaussian_radius,
    with_range,
)
from fsd.model.types import PointBatch, Targets
from fsd.ops.boxes import iou_3d

BOXES = np.array(
    [
        [8.0, 3.0, 0.8, 4.5, 1.9, 1.6, 0.3],  # car
        [12.0, -10.0, 1.6, 8.0, 2.5, 3.2, -1.2],  # truck
        [-5.0, -6.0, 0.9, 0.7, 0.7, 1.8, 0.0],  # pedestrian
        [-12.0, 9.0, 0.85, 1.8, 0.6, 1.7, 2.0],  # cyclist
    ],
    np.float32,
)
LABELS = np.array([0, 1, 3, 4], np.int64)


def handmade_frame(seed: int = 0, extent: float = 24.0) -> np.ndarray:
    """Ground grid plus points filling each of BOXES: [N, 4] float32 (x, y, z, intensity)."""
    rng = np.random.default_rng(seed)
    g = np.arange(-extent, extent, 1.0)
    gx, gy = np.meshgrid(g, g)
    ground = np.stack([gx.ravel(), gy.ravel(), rng.normal(0, 0.02, gx.size), np.full(gx.size, 0.2)], 1)
    parts = [ground]
    for x, y, z, length, width, height, yaw in BOXES:
        local = (rng.random((300, 3)) - 0.5) * np.array([length, width, height])
        c, s = math.cos(yaw), math.sin(yaw)
        px = x + c * local[:, 0] - s * local[:, 1]
        py = y + s * local[:, 0] + c * local[:, 1]
        parts.append(np.stack([px, py, z + local[:, 2], np.full(300, 0.8)], 1))
    return np.concatenate(parts).astype(np.float32)


def small_model(seed: int = 0) -> DenseDetector:
    torch.manual_seed(seed)
    return DenseDetector(with_range(PRESETS["tiny"], 25.6), DENSE_PRESETS["tiny"])


def batch_of(clouds: list[np.ndarray]) -> PointBatch:
    pts = torch.from_numpy(np.concatenate(clouds)) if clouds else torch.zeros(0, 4)
    idx = torch.cat([torch.full((len(c),), i, dtype=torch.long) for i, c in enumerate(clouds)])
    return PointBatch(pts, idx, len(clouds))


def targets_of(n: int) -> Targets:
    boxes = torch.from_numpy(np.concatenate([BOXES] * n))
    labels = torch.from_numpy(np.concatenate([LABELS] * n))
    bb = torch.arange(n).repeat_interleave(len(BOXES))
    return Targets(boxes, labels, bb)


def test_output_shapes_and_loss_contract():
    model = small_model().eval()
    batch = batch_of([handmade_frame(0), handmade_frame(1)])
    with torch.no_grad():
        out = model(batch)
    d = len(out.boxes)
    assert out.boxes.shape == (d, 7) and out.scores.shape == (d,) and out.labels.shape == (d,)
    assert out.det_batch.shape == (d,) and out.losses is None
    assert out.labels.dtype == torch.int64 and out.det_batch.dtype == torch.int64
    if d:
        assert int(out.labels.min()) >= 0 and int(out.labels.max()) < model.cfg.num_classes
        assert set(out.det_batch.tolist()) <= {0, 1}
        assert bool((out.boxes[:, 3:6] > 0).all())
    # at most max_det per sample, ordered by sample then descending score
    for b in (0, 1):
        s = out.scores[out.det_batch == b]
        assert len(s) <= model.cfg.test.max_det
        assert bool((s[:-1] >= s[1:]).all())
    assert out.stats["bev_cells"] == 128 * 128
    model.train()
    out = model(batch, targets_of(2))
    assert set(out.losses) == {"loss_heatmap", "loss_reg"}
    assert all(torch.isfinite(v) and v.ndim == 0 for v in out.losses.values())


def test_empty_inputs():
    model = small_model().eval()
    empty = PointBatch(torch.zeros(0, 4), torch.zeros(0, dtype=torch.long), 1)
    with torch.no_grad():
        out = model(empty)
    assert out.boxes.shape[1] == 7 and out.stats["voxels"] == 0
    model.train()
    no_gt = Targets(torch.zeros(0, 7), torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long))
    out = model(batch_of([handmade_frame(0)]), no_gt)
    loss = sum(out.losses.values())
    assert torch.isfinite(loss)
    loss.backward()


def test_gradients_reach_every_parameter():
    model = small_model(1).train()
    out = model(batch_of([handmade_frame(0), handmade_frame(2)]), targets_of(2))
    sum(out.losses.values()).backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert not missing, missing
    assert all(bool(torch.isfinite(p.grad).all()) for p in model.parameters())


def test_scatter_matches_loop_and_pools_stacked_voxels():
    cfg = with_range(PRESETS["tiny"], 4.0)
    cfg = replace(cfg, voxel=replace(cfg.voxel, voxel_size=(0.4, 0.4, 1.0)))  # 6 voxels per pillar
    model = DenseDetector(cfg, DENSE_PRESETS["tiny"])
    coords = torch.tensor([[0, 3, 5, 0], [0, 3, 5, 2], [1, 0, 0, 1], [1, 19, 19, 5]])  # (b, ix, iy, iz)
    feats = torch.tensor([[1.0, 5.0], [2.0, -1.0], [3.0, 3.0], [4.0, 4.0]])
    canvas = model._scatter(feats, coords, 2)
    hgt, wid = model.grid_shape()
    assert canvas.shape == (2, 2, hgt, wid) and hgt == wid == 20
    expect = torch.zeros(2, 2, hgt, wid)
    for (b, ix, iy, _), f in zip(coords.tolist(), feats, strict=True):
        expect[b, :, iy, ix] = torch.maximum(expect[b, :, iy, ix], f) if expect[b, :, iy, ix].any() else f
    assert torch.equal(canvas, expect)


def test_draw_heatmaps_matches_loop():
    ij = torch.tensor([[2, 3], [0, 0], [5, 5], [2, 4]])
    labels = torch.tensor([0, 1, 0, 0])
    bb = torch.tensor([0, 0, 1, 0])
    radius = torch.tensor([2, 1, 3, 2])
    heat = draw_heatmaps(ij, labels, bb, radius, (2, 2, 7, 6))
    expect = np.zeros((2, 2, 7, 6))
    for (i, j), k, b, r in zip(ij.tolist(), labels.tolist(), bb.tolist(), radius.tolist(), strict=True):
        sigma = (2 * r + 1) / 6
        for di in range(-r, r + 1):
            for dj in range(-r, r + 1):
                if 0 <= i + di < 7 and 0 <= j + dj < 6:
                    v = math.exp(-(di * di + dj * dj) / (2 * sigma * sigma))
                    expect[b, k, i + di, j + dj] = max(expect[b, k, i + di, j + dj], v)
    np.testing.assert_allclose(heat.numpy(), expect, rtol=1e-6, atol=1e-7)
    assert heat[0, 0, 2, 3] == 1 and heat[1, 0, 5, 5] == 1
    empty = draw_heatmaps(torch.zeros(0, 2, dtype=torch.long), bb[:0], bb[:0], bb[:0], (1, 2, 3, 3))
    assert empty.shape == (1, 2, 3, 3) and not empty.any()


def test_gaussian_radius_keeps_min_overlap():
    lw = torch.tensor([[5.6, 2.4], [10.0, 3.1], [1.0, 1.0], [20.0, 20.0], [0.9, 0.9]], dtype=torch.float64)
    for o in (0.1, 0.5, 0.7):
        r = gaussian_radius(lw[:, 0], lw[:, 1], o)
        for scale, tol in ((1.0, 1e-9), (1.05, 0.0)):
            a, b, rr = lw[:, 0], lw[:, 1], r * scale
            shift = (a - rr) * (b - rr) / (2 * a * b - (a - rr) * (b - rr))
            shrink = (a - 2 * rr) * (b - 2 * rr) / (a * b)
            grow = a * b / ((a + 2 * rr) * (b + 2 * rr))
            worst = torch.minimum(torch.minimum(shift, shrink), grow)
            if scale == 1.0:  # every case keeps the overlap and the binding one meets it exactly
                assert bool((worst >= o - tol).all()) and torch.allclose(worst, torch.full_like(worst, o))
            else:  # a larger radius breaks it
                assert bool((worst < o).all())
    r = gaussian_radius(torch.tensor([2.0, 4.0, 8.0]), torch.tensor([2.0, 4.0, 8.0]), 0.1)
    assert bool((r[1:] > r[:-1]).all())


def test_focal_loss_oracle():
    logits = torch.tensor([[2.0, -1.0, 0.5, -3.0]]).view(1, 1, 2, 2)
    target = torch.tensor([[1.0, 0.5, 0.0, 0.9]]).view(1, 1, 2, 2)
    loss, npos = gaussian_focal_loss(logits, target, 2.0, 4.0)
    expect = 0.0
    for x, t in zip(logits.flatten().tolist(), target.flatten().tolist(), strict=True):
        p = 1 / (1 + math.exp(-x))
        expect += -((1 - p) ** 2) * math.log(p) if t == 1 else -((1 - t) ** 4) * p**2 * math.log(1 - p)
    assert float(npos) == 1 and math.isclose(float(loss), expect, rel_tol=1e-5)


def test_decode_reads_box_at_peak():
    model = small_model().eval()
    k, hgt, wid = model.cfg.num_classes, 64, 64  # 0.8 m output cells over +-25.6 m
    heat = torch.full((1, k, hgt, wid), -10.0)
    reg = torch.zeros(1, 8, hgt, wid)
    heat[0, 2, 40, 10] = 3.0  # bus at row 40 (y), column 10 (x)
    reg[0, :, 40, 10] = torch.tensor(
        [0.1, -0.2, 1.5, math.log(12.0), math.log(2.5), math.log(3.0), 0.0, -1.0]
    )
    # the last two channels are sin and cos of twice the yaw (heading modulo pi): 2 * yaw = pi
    dets = model._decode(heat, reg)
    assert len(dets.boxes) == 1 and int(dets.labels[0]) == 2
    x = -25.6 + (10 + 0.5) * 0.8 + 0.1
    y = -25.6 + (40 + 0.5) * 0.8 - 0.2
    expect = torch.tensor([x, y, 1.5, 12.0, 2.5, 3.0, math.pi / 2])
    torch.testing.assert_close(dets.boxes[0], expect, atol=1e-4, rtol=1e-5)


def test_config_widths_are_derived():
    dcfg = DenseConfig(layer_strides=(1, 2), layer_channels=(8, 16), layer_nums=(1, 2), up_channels=4)
    model = DenseDetector(with_range(PRESETS["tiny"], 8.0), dcfg)
    assert model.backbone.out_channels == 8 and model.cfg.voxel.pc_range[3] == 8.0
    with pytest.raises(ValueError):
        DenseDetector(PRESETS["tiny"], DenseConfig(layer_strides=(1,), layer_channels=(8, 16)))


@pytest.mark.slow
def test_overfit_one_frame():
    torch.manual_seed(0)
    model = small_model(0).train()
    opt = torch.optim.Adam(model.parameters(), lr=5e-3)
    batch, targets = batch_of([handmade_frame(0)]), targets_of(1)
    first = None
    for _ in range(100):
        out = model(batch, targets)
        loss = sum(out.losses.values())
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    last = float(sum(model(batch, targets).losses.values()).detach())
    assert last * 5 <= first, (first, last)
    model.eval()
    with torch.no_grad():
        out = model(batch)
    gt = torch.from_numpy(BOXES)
    for m in range(len(gt)):
        same = out.labels == int(LABELS[m])
        ious = iou_3d(out.boxes[same], gt[m : m + 1]).flatten() if bool(same.any()) else torch.zeros(1)
        assert float(ious.max()) >= 0.5, (m, out.boxes[same][:3], float(ious.max()))
