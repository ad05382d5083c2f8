"""The shift-consistency loss (LossConfig.consistency) and the shifted pairs it trains on."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from fsd.config import PRESETS
from fsd.model.losses import shift_consistency_loss
from fsd.structures import Frame
from fsd.train import TrainConfig, shifted_copy, train


def _pair(n: int, k: int = 2):
    torch.manual_seed(0)
    logits = torch.randn(n, k + 1)
    votes = torch.randn(n, k, 3)
    batch_idx = torch.cat([torch.zeros(n, dtype=torch.long), torch.ones(n, dtype=torch.long)])
    return logits, votes, batch_idx


def test_identical_pair_costs_nothing_and_a_changed_point_costs_something():
    logits, votes, batch_idx = _pair(5)
    same = shift_consistency_loss(torch.cat([logits, logits]), torch.cat([votes, votes]), batch_idx, True)
    assert float(same) == 0.0
    other = logits.clone()
    other[2] += torch.tensor([4.0, -4.0, 0.0])  # one point's class probabilities move
    moved = torch.cat([logits, other]).requires_grad_(True)
    loss = shift_consistency_loss(moved, torch.cat([votes, votes]), batch_idx, True)
    assert float(loss.detach()) > 0.01
    loss.backward()
    assert moved.grad is not None and moved.grad[[2, 7]].abs().sum() > 0  # only the changed point's pair
    assert moved.grad[[0, 1, 3, 4, 5, 6, 8, 9]].abs().sum() == 0
    votes_b = votes.clone()
    votes_b[0] += 1.0  # a vote moves: costs in proportion to the point's foreground probability
    assert (
        float(
            shift_consistency_loss(torch.cat([logits, logits]), torch.cat([votes, votes_b]), batch_idx, True)
        )
        > 0
    )


def test_pairs_that_kept_different_point_counts_are_left_out():
    logits, votes, _ = _pair(4)
    batch_idx = torch.tensor([0, 0, 0, 0, 1, 1, 1])  # the second sample lost a point at the range border
    loss = shift_consistency_loss(logits[:7] * 3, votes[:7] * 2, batch_idx, False)
    assert float(loss) == 0.0 and loss.requires_grad is False


def test_shifted_copy_moves_points_and_boxes_alike_and_leaves_the_original():
    frame = Frame(
        points=np.array([[1.0, 2.0, 0.5, 0.3]], np.float32),
        boxes=np.array([[1.0, 2.0, 0.8, 4.0, 2.0, 1.6, 0.1]], np.float32),
        labels=np.array([0]),
    )
    moved = shifted_copy(frame, np.random.default_rng(3), 0.2)
    d = moved.points[0, :2] - frame.points[0, :2]
    assert np.all(np.abs(d) <= 0.2) and np.any(d != 0)
    np.testing.assert_allclose(moved.boxes[0, :2] - frame.boxes[0, :2], d, atol=1e-6)
    np.testing.assert_array_equal(moved.points[0, 2:], frame.points[0, 2:])
    np.testing.assert_array_equal(moved.boxes[0, 2:], frame.boxes[0, 2:])
    assert frame.points[0, 0] == 1.0  # the original is not modified


def test_training_with_consistency_logs_the_term_and_needs_an_even_batch(tmp_path):
    from fsd.data.sources import SimTrainSource
    from fsd.sim import SimConfig

    sim = replace(SimConfig.training(), scene_range_m=25.0, max_range_m=30.0, max_rays=6000)
    tiny = PRESETS["tiny"]
    cfg = replace(
        tiny,
        grouping=replace(tiny.grouping, warmup_steps=2, buffer_steps=2),
        loss=replace(tiny.loss, consistency=1.0),
    )
    source = SimTrainSource(2, sim, augment=False)
    tcfg = TrainConfig(steps=2, batch_size=2, num_frames=2, ckpt_every=100, log_every=1, lr=1e-3)
    train(cfg, source, tmp_path / "run", tcfg, progress=False)
    header, *rows = (tmp_path / "run" / "log.csv").read_text().splitlines()
    col = header.split(",").index("loss_consist")
    assert len(rows) == 2 and all(float(r.split(",")[col]) >= 0 for r in rows)
    with pytest.raises(ValueError, match="must be even"):
        train(cfg, source, tmp_path / "odd", replace(tcfg, batch_size=3), progress=False)


def test_shift_pair_keeps_the_same_points_inside_the_range():
    from fsd.train import shift_pair

    pts = np.array([[0.0, 0.0, 0.0, 0.1], [9.95, 0.0, 0.0, 0.2], [-9.9, 5.0, 0.0, 0.3]], np.float32)
    frame = Frame(points=pts, boxes=np.zeros((0, 7), np.float32), labels=np.zeros(0, np.int64))
    inner, moved = shift_pair(frame, np.random.default_rng(0), 0.2, (-10.0, -10.0, -1.0, 10.0, 10.0, 5.0))
    np.testing.assert_array_equal(inner.points, pts[[0]])  # the points within 0.2 m of the border are gone
    assert len(moved.points) == 1 and np.all(np.abs(moved.points[0, :2]) <= 0.2)
