"""The basic losses of fsd/model/losses.py against hand formulas: sigmoid focal loss, the soft-label BCE and the
paper's IoU score target."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from fsd.model.losses import iou_soft_label, sigmoid_focal_loss, soft_bce_with_logits


def _focal_by_hand(x: float, t: float, alpha: float, gamma: float) -> float:
    """Focal loss of one logit x for target t in {0, 1} (Lin et al. 2017, eq. 5)."""
    p = 1.0 / (1.0 + math.exp(-x))
    if t == 1.0:
        return -alpha * (1 - p) ** gamma * math.log(p)
    return -(1 - alpha) * p**gamma * math.log(1 - p)


@pytest.mark.parametrize("alpha, gamma", [(0.25, 2.0), (0.8, 3.0), (0.5, 0.0)])
def test_sigmoid_focal_loss_matches_the_formula(alpha, gamma):
    logits = torch.tensor([[-3.0, -0.5, 0.0], [0.7, 2.0, 4.5]], dtype=torch.float64)
    targets = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 1.0]], dtype=torch.float64)
    want = sum(
        _focal_by_hand(float(x), float(t), alpha, gamma)
        for x, t in zip(logits.flatten(), targets.flatten(), strict=True)
    )
    got = sigmoid_focal_loss(logits, targets, alpha, gamma)
    assert got.shape == ()
    assert float(got) == pytest.approx(want, rel=1e-9)


def test_sigmoid_focal_loss_without_focusing_is_weighted_bce():
    logits = torch.randn(50, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    targets = (torch.rand(50, 4, generator=torch.Generator().manual_seed(1)) < 0.3).double()
    bce = F.binary_cross_entropy_with_logits(logits, targets, reduction="sum")
    assert float(sigmoid_focal_loss(logits, targets, 0.5, 0.0)) == pytest.approx(0.5 * float(bce), rel=1e-9)
    # focusing only lowers the loss of each element (|1 - p_t| < 1)
    assert float(sigmoid_focal_loss(logits, targets, 0.5, 2.0)) < 0.5 * float(bce)


def test_soft_bce_is_zero_at_the_target_and_positive_elsewhere():
    q = torch.tensor([0.0, 0.1, 0.35, 0.5, 0.9, 1.0], dtype=torch.float64)
    at_q = torch.logit(q.clamp(1e-12, 1 - 1e-12))  # q = 0 and 1 need (almost) infinite logits
    assert abs(float(soft_bce_with_logits(at_q, q))) < 1e-9
    for shift in (-1.0, -0.1, 0.1, 1.0):
        assert float(soft_bce_with_logits(at_q + shift, q)) > 0
    # equal to the mean BCE minus the targets' mean entropy, by hand
    x = torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64)
    qq = torch.tensor([0.2, 0.5, 0.7], dtype=torch.float64)
    p = torch.sigmoid(x)
    bce = -(qq * p.log() + (1 - qq) * (1 - p).log())
    entropy = -(qq * qq.log() + (1 - qq) * (1 - qq).log())
    assert float(soft_bce_with_logits(x, qq)) == pytest.approx(float((bce - entropy).mean()), rel=1e-9)


def test_soft_bce_has_the_gradients_of_bce():
    x = torch.tensor([0.3, -1.2, 2.0, 0.0], dtype=torch.float64, requires_grad=True)
    q = torch.tensor([0.2, 0.5, 0.7, 1.0], dtype=torch.float64)
    soft_bce_with_logits(x, q).backward()
    torch.testing.assert_close(x.grad, (torch.sigmoid(x.detach()) - q) / len(q))


def test_iou_soft_label_is_the_papers_target():
    iou = torch.tensor([0.0, 0.1, 0.25, 0.3, 0.5, 0.6, 0.75, 0.9, 1.0])
    want = [min(1.0, max(0.0, 2 * float(v) - 0.5)) for v in iou]
    assert iou_soft_label(iou).tolist() == pytest.approx(want, abs=1e-7)
    assert iou_soft_label(iou).tolist() == pytest.approx([0, 0, 0, 0.1, 0.5, 0.7, 1, 1, 1], abs=1e-6)
