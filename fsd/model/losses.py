"""Loss functions of FSD (Sec. 3.5): sigmoid focal loss, L1 and the IoU soft-label BCE, and the losses of each
stage (segmentation + votes, box per group, group correction)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor

from fsd.model.box_head import direction_loss, encode_box
from fsd.model.group_correction import decode_residual, encode_residual, reversed_target
from fsd.model.seg_vote_head import decode_vote, encode_vote
from fsd.model.targets import match_proposals
from fsd.ops.boxes import iou_3d_aligned

if TYPE_CHECKING:
    from fsd.config import FSDConfig
    from fsd.model.types import BoxPredictions, Targets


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


# ----------------------------------------------------------------------------------------------------------
# The detector's losses, one function per stage (called by the stage that owns them in fsd/model/fsd.py)

REG_WEIGHTS = (0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.2, 0.2)  # centre, size, sin/cos yaw (official RPN)


def shift_consistency_loss(
    seg_logits: Tensor, vote_codes: Tensor, batch_idx: Tensor, softmax: bool
) -> Tensor:
    """Shift consistency over pairs of samples (2k, 2k + 1) that are one cloud moved in x/y (Targets.pairs).

    The cloud moved by a few cm must give each point the same class probabilities and the same vote (votes are
    offsets, so a shift leaves them unchanged): mean over paired points of the squared difference of the
    probabilities, plus the L1 difference of each class's vote code weighted by the point's probability of that
    class (background points and the other classes' vote channels are not supervised). A pair whose two samples
    keep different point counts is left out (fsd.train.shift_pair makes them equal; this only guards other
    callers). seg_logits [N, S], vote_codes [N, K, 3], batch_idx [N]."""
    probs = seg_logits.float().softmax(dim=1) if softmax else seg_logits.float().sigmoid()  # [N, S]
    counts = torch.bincount(batch_idx)
    num_pairs = len(counts) // 2
    a_rows, b_rows = [], []
    starts = torch.cumsum(counts, 0) - counts
    for k in range(num_pairs):
        na, nb = int(counts[2 * k]), int(counts[2 * k + 1])
        if na == nb and na > 0:
            a0, b0 = int(starts[2 * k]), int(starts[2 * k + 1])
            a_rows.append(torch.arange(a0, a0 + na, device=seg_logits.device))
            b_rows.append(torch.arange(b0, b0 + nb, device=seg_logits.device))
    if not a_rows:
        return seg_logits.sum() * 0.0
    ia, ib = torch.cat(a_rows), torch.cat(b_rows)
    pa, pb = probs[ia], probs[ib]
    sem = (pa - pb).pow(2).sum(dim=1).mean()
    k = vote_codes.shape[1]
    weight = pa[:, :k].detach()  # [P, K] each class's vote channel counts by the point's probability of it
    vote_diff = (vote_codes[ia] - vote_codes[ib]).abs().sum(dim=2)  # [P, K]
    vote = (vote_diff * weight).sum() / weight.sum().clamp_min(1.0)
    return sem + vote


def segmentation_losses(
    cfg: FSDConfig, seg_logits: Tensor, vote_codes: Tensor, xyz: Tensor, point_box: Tensor, targets: Targets
) -> dict[str, Tensor]:
    """L_sem and L_vote (Sec. 3.2) of points xyz [N, 3] whose first containing box is point_box [N] (or -1).

    Votes are supervised on the ground-truth class's channel of foreground points only.
    """
    k = cfg.num_classes
    head = cfg.head
    fg = point_box >= 0  # [N]
    labels = torch.where(fg, targets.labels[point_box.clamp_min(0)], torch.full_like(point_box, k))
    num_fg = max(1.0, float(fg.sum()))
    if head.seg_loss == "softmax":
        # cross entropy over K classes + background (last), background weighted down; mean over weights
        weights = torch.ones(k + 1, device=seg_logits.device)
        if head.class_weight:
            weights[:k] = torch.tensor(head.class_weight, dtype=weights.dtype, device=weights.device)
        weights[k] = head.bg_weight
        ce = F.cross_entropy(seg_logits, labels, reduction="none")  # [N]
        point_w = weights[labels]  # [N]
        sem = (ce * point_w).sum() / point_w.sum().clamp_min(1e-6)
    else:
        onehot = F.one_hot(labels, k + 1)[:, :k].to(seg_logits.dtype)  # [N, K]
        sem = sigmoid_focal_loss(seg_logits, onehot, head.focal_alpha, head.focal_gamma) / num_fg
    w = cfg.loss
    if bool(fg.any()):
        fg_idx = torch.nonzero(fg).flatten()
        box = targets.boxes[point_box[fg_idx]]  # [P, 7]
        offset = box[:, :3] - xyz[fg_idx]  # [P, 3] metres
        pred = vote_codes[fg_idx, labels[fg_idx]]  # [P, 3]  the ground-truth class's channel only
        if head.vote_loss == "metric":
            scale = (0.5 * torch.sqrt(box[:, 3] ** 2 + box[:, 4] ** 2)).clamp_min(0.5)  # [P]
            vote = ((decode_vote(pred) - offset).abs().sum(dim=1) / scale).sum() / num_fg
        else:
            vote = F.l1_loss(pred, encode_vote(offset), reduction="sum") / num_fg
    else:
        vote = zero_loss(vote_codes)
    return {"loss_sem": w.sem * sem, "loss_vote": w.vote * vote}


def box_losses(
    cfg: FSDConfig, cls_logits: Tensor, reg: Tensor, base: Tensor, box: Tensor, targets: Targets
) -> dict[str, Tensor]:
    """Focal class loss and weighted L1 regression of one box per element; box [R] is -1 or a GT index."""
    pos = box >= 0
    k = cfg.num_classes
    labels = torch.where(pos, targets.labels[box.clamp_min(0)], torch.full_like(box, k))
    onehot = F.one_hot(labels, k + 1)[:, :k].to(cls_logits.dtype)
    num_pos = max(1.0, float(pos.sum()))
    cls = sigmoid_focal_loss(cls_logits, onehot, 0.25, 2.0) / num_pos
    out = {"loss_cls": cfg.loss.cls * cls}
    if bool(pos.any()):
        gt = targets.boxes[box[pos]]  # [R+, 7]
        target = encode_box(gt, base[pos])  # [R+, 8]
        weights = torch.tensor(REG_WEIGHTS, device=reg.device)
        reg_loss = ((reg[pos, :8] - target).abs() * weights).sum() / num_pos
        if reg.shape[1] >= 10:
            out["loss_dir"] = cfg.loss.dir * direction_loss(reg[pos], gt[:, 6]) / num_pos
    else:
        reg_loss = zero_loss(reg)
        if reg.shape[1] >= 10:
            out["loss_dir"] = zero_loss(reg)
    out["loss_reg"] = cfg.loss.reg * reg_loss
    return out


def correction_losses(
    cfg: FSDConfig, res: Tensor, iou_logits: Tensor, nonempty: Tensor, rois: BoxPredictions, targets: Targets
) -> dict[str, Tensor]:
    """L_res (L1 on positives: same-class 3D IoU >= the class's pos_iou) and L_iou (Sec. 3.4) of proposals."""
    w = cfg.loss
    best_iou, gt_idx = match_proposals(rois.boxes, rois.labels, rois.batch, targets)
    pos_thr = torch.tensor(cfg.correction.pos_iou, device=res.device)[rois.labels]
    pos = (best_iou >= pos_thr) & nonempty & (gt_idx >= 0)
    out = {}
    if bool(pos.any()):
        gt = targets.boxes[gt_idx[pos]]
        target = encode_residual(gt, rois.boxes[pos])
        res_loss = F.l1_loss(res[pos, :7], target, reduction="sum") / max(1.0, float(pos.sum()))
        if res.shape[1] >= 8:
            flip = reversed_target(gt[:, 6], rois.boxes[pos, 6])
            out["loss_flip"] = w.dir * F.binary_cross_entropy_with_logits(res[pos, 7], flip)
    else:
        res_loss = zero_loss(res)
        if res.shape[1] >= 8:
            out["loss_flip"] = zero_loss(res)
    if bool(nonempty.any()):
        # the IoU branch scores the refined box: q from its IoU with the matched ground truth
        refined = decode_residual(res.detach(), rois.boxes)
        has_gt = gt_idx >= 0
        iou_ref = torch.zeros_like(best_iou)
        if bool(has_gt.any()):
            iou_ref[has_gt] = iou_3d_aligned(refined[has_gt], targets.boxes[gt_idx[has_gt]])
        q = iou_soft_label(iou_ref)
        iou_loss = soft_bce_with_logits(iou_logits[nonempty], q[nonempty])
    else:
        iou_loss = zero_loss(iou_logits)
    return {"loss_res": w.res * res_loss, "loss_iou": w.iou * iou_loss, **out}
