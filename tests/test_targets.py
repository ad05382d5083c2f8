"""fsd/model/targets.py against slow, obvious loops: the first containing box of each point, and the best
same-sample, same-class match of each proposal (3D IoU by shapely)."""

from __future__ import annotations

import math

import numpy as np
import torch
from shapely.geometry import Polygon

from fsd.model.targets import first_containing_box, match_proposals
from fsd.model.types import Targets


def _inside(point: np.ndarray, box: np.ndarray) -> bool:
    """Whether one point (x, y, z) lies in one box (x, y, z, l, w, h, yaw), boundary included."""
    x, y, z, ln, w, h, yaw = (float(v) for v in box)
    dx, dy = float(point[0]) - x, float(point[1]) - y
    lx = dx * math.cos(yaw) + dy * math.sin(yaw)
    ly = -dx * math.sin(yaw) + dy * math.cos(yaw)
    return abs(lx) <= ln / 2 and abs(ly) <= w / 2 and abs(float(point[2]) - z) <= h / 2


def _polygon(box: np.ndarray) -> Polygon:
    x, y, _, ln, w, _, yaw = (float(v) for v in box)
    c, s = math.cos(yaw), math.sin(yaw)
    corners = [(sx * ln / 2, sy * w / 2) for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    return Polygon([(x + c * u - s * v, y + s * u + c * v) for u, v in corners])


def _iou_3d(a: np.ndarray, b: np.ndarray) -> float:
    """3D IoU of two boxes: BEV polygon intersection times z overlap over the union volume."""
    area = _polygon(a).intersection(_polygon(b)).area
    dz = min(a[2] + a[5] / 2, b[2] + b[5] / 2) - max(a[2] - a[5] / 2, b[2] - b[5] / 2)
    inter = area * max(0.0, float(dz))
    union = a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - inter
    return float(inter / union)


def _random_boxes(rng: np.random.Generator, n: int, spread: float) -> np.ndarray:
    centre = rng.uniform(-spread, spread, (n, 3)) * np.array([1.0, 1.0, 0.2])
    size = rng.uniform(1.0, 4.0, (n, 3))
    yaw = rng.uniform(-math.pi, math.pi, (n, 1))
    return np.concatenate([centre, size, yaw], axis=1)


def _targets(boxes: np.ndarray, labels: np.ndarray, box_batch: np.ndarray) -> Targets:
    return Targets(
        torch.from_numpy(boxes).float(), torch.from_numpy(labels).long(), torch.from_numpy(box_batch).long()
    )


def test_first_containing_box_matches_a_loop():
    rng = np.random.default_rng(0)
    # overlapping boxes in three samples (sample 2 has points but no box, box 9 sits in sample 3 without
    # points), so "first", "same sample" and "no box" all matter
    boxes = _random_boxes(rng, 10, spread=3.0)
    box_batch = np.array([0, 0, 0, 0, 1, 1, 1, 1, 0, 3])
    xyz = rng.uniform(-5, 5, (3000, 3)) * np.array([1.0, 1.0, 0.3])
    batch_idx = rng.integers(0, 3, len(xyz))
    targets = _targets(boxes, np.zeros(10, dtype=np.int64), box_batch)

    got = first_containing_box(torch.from_numpy(xyz).float(), torch.from_numpy(batch_idx), targets)

    want = np.full(len(xyz), -1)
    for i, (p, b) in enumerate(zip(xyz.astype(np.float32), batch_idx, strict=True)):
        for m, box in enumerate(boxes.astype(np.float32)):
            if box_batch[m] == b and _inside(p, box):
                want[i] = m
                break
    assert got.dtype == torch.long
    np.testing.assert_array_equal(got.numpy(), want)
    # the case is not trivial: points in several boxes, points in none, every sample's boxes used
    inside_counts = [
        sum(box_batch[m] == b and _inside(p, box) for m, box in enumerate(boxes))
        for p, b in zip(xyz, batch_idx, strict=True)
    ]
    assert max(inside_counts) >= 2 and (want == -1).any()
    assert {int(box_batch[m]) for m in want[want >= 0]} == {0, 1}


def test_first_containing_box_without_points_or_boxes():
    targets = _targets(np.zeros((0, 7)), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
    xyz = torch.rand(5, 3)
    assert first_containing_box(xyz, torch.zeros(5, dtype=torch.long), targets).tolist() == [-1] * 5
    one = _targets(
        np.array([[0, 0, 0, 2, 2, 2, 0.0]]), np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64)
    )
    assert first_containing_box(torch.zeros(0, 3), torch.zeros(0, dtype=torch.long), one).shape == (0,)


def test_match_proposals_matches_a_loop():
    rng = np.random.default_rng(1)
    gt = _random_boxes(rng, 12, spread=6.0)
    labels = rng.integers(0, 3, 12)
    box_batch = rng.integers(0, 2, 12)
    # proposals: jittered copies of ground truth (some relabelled or moved to the other sample) plus noise
    src = rng.integers(0, 12, 40)
    rois = gt[src] + rng.normal(0, 0.3, (40, 7)) * np.array([1, 1, 0.3, 0.2, 0.2, 0.2, 0.3])
    rois[:, 3:6] = np.abs(rois[:, 3:6]) + 0.2
    roi_labels = np.where(rng.random(40) < 0.2, rng.integers(0, 3, 40), labels[src])
    roi_batch = np.where(rng.random(40) < 0.2, 1 - box_batch[src], box_batch[src])
    rois = np.concatenate([rois, _random_boxes(rng, 10, spread=30.0)])  # mostly far from everything
    roi_labels = np.concatenate([roi_labels, rng.integers(0, 3, 10)])
    roi_batch = np.concatenate([roi_batch, rng.integers(0, 2, 10)])

    best, idx = match_proposals(
        torch.from_numpy(rois).float(),
        torch.from_numpy(roi_labels).long(),
        torch.from_numpy(roi_batch).long(),
        _targets(gt, labels, box_batch),
    )

    want_best, want_idx = np.zeros(len(rois)), np.full(len(rois), -1)
    for r in range(len(rois)):
        for m in range(len(gt)):
            if roi_batch[r] != box_batch[m] or roi_labels[r] != labels[m]:
                continue
            iou = _iou_3d(rois[r], gt[m])
            if iou > want_best[r]:
                want_best[r], want_idx[r] = iou, m
    np.testing.assert_allclose(best.numpy(), want_best, atol=1e-4)
    np.testing.assert_array_equal(idx.numpy(), want_idx)
    assert (want_idx >= 0).sum() >= 20 and (want_idx == -1).sum() >= 5  # both outcomes exercised


def test_match_proposals_empty():
    gt = _targets(
        np.array([[0, 0, 0, 2, 2, 2, 0.0]]), np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64)
    )
    none = _targets(np.zeros((0, 7)), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
    rois = torch.tensor([[0, 0, 0, 2, 2, 2, 0.0]])
    best, idx = match_proposals(
        rois, torch.zeros(1, dtype=torch.long), torch.zeros(1, dtype=torch.long), none
    )
    assert best.tolist() == [0.0] and idx.tolist() == [-1]
    best, idx = match_proposals(
        torch.zeros(0, 7), torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long), gt
    )
    assert best.shape == (0,) and idx.shape == (0,)
