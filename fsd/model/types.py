"""Typed bundles passed between FSD stages (frozen dataclasses of tensors)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor


@dataclass(frozen=True)
class PointBatch:
    """Concatenated clouds: points [N, F] float32 (x, y, z, intensity, ...), batch_idx [N] int64."""

    points: Tensor
    batch_idx: Tensor
    batch_size: int
    profile: bool = False  # record per-stage wall times (synchronises CUDA between stages)


@dataclass(frozen=True)
class Targets:
    """Ground truth of a batch: boxes [M, 7], labels [M] int64 in [0, K), box_batch [M] int64.

    step is the training iteration, which drives the foreground warm-up schedule. pairs: samples 2k and 2k + 1
    are one cloud, the second moved in x/y (its boxes with it), for the shift-consistency loss.
    """

    boxes: Tensor
    labels: Tensor
    box_batch: Tensor
    step: int = 1 << 30
    pairs: bool = False


@dataclass(frozen=True)
class Groups:
    """Class-aware instance groups (Sec. 3.2) over foreground point copies.

    point_idx [P] int64 index into the batch's points; point_to_group [P] int64 in [0, G);
    voted [P, 3] voted centres; group_class [G], group_batch [G] int64; group_center [G, 3] mean vote.
    """

    point_idx: Tensor
    point_to_group: Tensor
    voted: Tensor
    num_groups: int
    group_class: Tensor
    group_batch: Tensor
    group_center: Tensor


@dataclass(frozen=True)
class BoxPredictions:
    """One box per group or proposal: boxes [R, 7], scores [R], labels [R] int64, batch [R] int64."""

    boxes: Tensor
    scores: Tensor
    labels: Tensor
    batch: Tensor

    def __len__(self) -> int:
        return len(self.boxes)

    def __getitem__(self, index: Tensor) -> BoxPredictions:
        """The rows selected by a bool mask [R] or an index tensor, in every field."""
        return BoxPredictions(self.boxes[index], self.scores[index], self.labels[index], self.batch[index])

    def detach(self) -> BoxPredictions:
        return BoxPredictions(self.boxes.detach(), self.scores.detach(), self.labels, self.batch)

    @staticmethod
    def cat(parts: list[BoxPredictions]) -> BoxPredictions:
        """Rows of several predictions concatenated, field by field."""
        return BoxPredictions(
            torch.cat([p.boxes for p in parts]),
            torch.cat([p.scores for p in parts]),
            torch.cat([p.labels for p in parts]),
            torch.cat([p.batch for p in parts]),
        )


@dataclass(frozen=True)
class FSDOutput:
    """Result of FSD.forward: final detections per batch; losses iff targets were given."""

    boxes: Tensor  # [D, 7]
    scores: Tensor  # [D]
    labels: Tensor  # [D] int64
    det_batch: Tensor  # [D] int64 sample index
    losses: dict[str, Tensor] | None = None
    stats: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class PointStage:
    """Stage-1 per-point outputs (Sec. 3.1-3.2) of the points inside the model's range.

    points [N, F], batch_idx [N] int64, point_to_voxel [N] int64, voxel_feats [V, C] (encoder output),
    voxel_offset [N, 3] metres (point minus its voxel centre), seg_logits [N, S] (S = K sigmoid or K + 1
    softmax), vote_codes [N, K, 3] (sqrt-encoded), votes [N, K, 3] decoded offsets in metres, class_scores
    [N, K] foreground probabilities.
    """

    points: Tensor
    batch_idx: Tensor
    point_to_voxel: Tensor
    voxel_feats: Tensor
    voxel_offset: Tensor
    seg_logits: Tensor
    vote_codes: Tensor
    votes: Tensor
    class_scores: Tensor


@dataclass(frozen=True)
class StageOutputs:
    """Every stage of one forward (FSD.forward_stages), for losses, diagnostics and benchmarks.

    points and groups are None for the plain variant; rois and refined are None unless the variant is
    full. stage1: one box per group (plain: per voxel); rois: the proposals into group correction; refined:
    the corrected proposals with their final scores, before the final NMS; detections: the final boxes.
    """

    points: PointStage | None
    groups: Groups | None
    stage1: BoxPredictions
    rois: BoxPredictions | None
    refined: BoxPredictions | None
    detections: BoxPredictions
    losses: dict[str, Tensor] | None
    stats: dict[str, float]
