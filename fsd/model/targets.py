"""Assignment of ground truth to points, groups and proposals (FSD Sec. 3.2-3.4)."""

from __future__ import annotations

import torch
from torch import Tensor

from fsd.model.types import Targets
from fsd.ops.boxes import iou_3d, points_in_boxes_pairs


def first_containing_box(xyz: Tensor, batch_idx: Tensor, targets: Targets) -> Tensor:
    """Index [N] int64 of the first ground-truth box of the same sample that contains each point, else -1."""
    n = len(xyz)
    out = torch.full((n,), len(targets.boxes), dtype=torch.long, device=xyz.device)
    if n and len(targets.boxes):
        pidx, bidx = points_in_boxes_pairs(xyz, batch_idx, targets.boxes, targets.box_batch)
        out = out.scatter_reduce(0, pidx, bidx, reduce="amin", include_self=True)
    out[out == len(targets.boxes)] = -1
    return out


def match_proposals(
    rois: Tensor, roi_labels: Tensor, roi_batch: Tensor, targets: Targets
) -> tuple[Tensor, Tensor]:
    """Best 3D IoU [R] of each proposal with same-sample, same-class ground truth, and that box's index [R]."""
    r = len(rois)
    if r == 0 or len(targets.boxes) == 0:
        return rois.new_zeros(r), torch.full((r,), -1, dtype=torch.long, device=rois.device)
    iou = iou_3d(rois, targets.boxes)  # [R, M]
    same = (roi_batch[:, None] == targets.box_batch[None]) & (roi_labels[:, None] == targets.labels[None])
    iou = torch.where(same, iou, torch.zeros_like(iou))
    best, idx = iou.max(dim=1)
    idx = torch.where(best > 0, idx, torch.full_like(idx, -1))
    return best, idx
