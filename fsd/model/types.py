"""Typed bundles passed between FSD stages (frozen dataclasses of tensors)."""

from __future__ import annotations

from dataclasses import dataclass, field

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

    step is the training iteration, which drives the foreground warm-up schedule.
    """

    boxes: Tensor
    labels: Tensor
    box_batch: Tensor
    step: int = 1 << 30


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


@dataclass(frozen=True)
class FSDOutput:
    """Result of FSD.forward: final detections per batch; losses iff targets were given."""

    boxes: Tensor  # [D, 7]
    scores: Tensor  # [D]
    labels: Tensor  # [D] int64
    det_batch: Tensor  # [D] int64 sample index
    losses: dict[str, Tensor] | None = None
    stats: dict[str, float] = field(default_factory=dict)
