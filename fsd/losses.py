"""Loss functions of FSD (Sec. 3.5): sigmoid focal loss, L1 and the IoU soft-label BCE."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, alpha: float, gamma: float) -> Tensor:
    """Summed focal loss of logits [..., K] against {0, 1} targets of the same shape."""
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return (alpha_t * (1 - p_t) ** gamma * ce).sum()


def soft_bce_with_logits(logits: Tensor, q: Tensor) -> Tensor:
    """Mean BCE against soft targets q minus the targets' entropy: the same gradients as BCE, and zero
    when the prediction equals q (so the loss value shows how far the IoU branch is from its target)."""
    bce = F.binary_cross_entropy_with_logits(logits, q, reduction="none")
    entropy = F.binary_cross_entropy(q, q, reduction="none")
    return (bce - entropy).mean()


def iou_soft_label(iou: Tensor) -> Tensor:
    """The paper's IoU score target q = min(1, max(0, 2 * IoU - 0.5))."""
    return (2 * iou - 0.5).clamp(0.0, 1.0)


def zero_loss(*tensors: Tensor) -> Tensor:
    """A zero that keeps the graph connected to the given tensors (so every parameter gets a gradient)."""
    return sum((t.sum() * 0.0 for t in tensors), torch.zeros((), device=tensors[0].device))
