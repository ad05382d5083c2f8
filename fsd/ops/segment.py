"""Segment reductions: the dynamic pooling and broadcast of FSD Sec. 3.3.1 (SIR).

A *segment* is the set of rows that share an id (a voxel, a group, a box). Every op here takes
``values [N, C]`` and ``ids [N] int64`` in ``[0, S)`` with ``S = num_segments`` and never sorts:
reductions scatter, broadcasts gather with ``index_select`` (see reference/cpu_ops.md Sec. 1 for the
measurements behind each choice). Empty segments reduce to 0. No host syncs.
"""

from __future__ import annotations

import torch
from torch import Tensor


class _SegmentMax(torch.autograd.Function):
    """Segment max with a backward that routes each (segment, channel) gradient to one argmax row."""

    @staticmethod
    def forward(ctx, values: Tensor, ids: Tensor, num_segments: int) -> Tensor:
        channels = values.shape[1]
        out = values.new_zeros((num_segments, channels))  # [S, C]
        if values.shape[0] > 0:
            index = ids[:, None].expand(-1, channels)  # [N, C]
            out.scatter_reduce_(0, index, values, reduce="amax", include_self=False)
        ctx.save_for_backward(values, ids, out)
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        values, ids, out = ctx.saved_tensors
        if not ctx.needs_input_grad[0]:
            return None, None, None
        num_rows, channels = values.shape
        num_segments = out.shape[0]
        grad_values = values.new_zeros((num_rows + 1, channels))  # [N + 1, C], last row is a sink
        if num_rows == 0:
            return grad_values[:0], None, None
        index = ids[:, None].expand(-1, channels)  # [N, C]
        is_max = values == out.index_select(0, ids)  # [N, C] bool
        rows = torch.arange(num_rows, device=values.device)[:, None].expand(-1, channels)  # [N, C]
        rows = torch.where(is_max, rows, num_rows)  # [N, C]
        argmax = torch.full((num_segments, channels), num_rows, dtype=torch.int64, device=values.device)
        argmax.scatter_reduce_(0, index, rows, reduce="amin", include_self=True)  # [S, C]
        grad_values.scatter_(0, argmax, grad_out.to(values.dtype))  # empty segments land in the sink
        return grad_values[:num_rows], None, None


def segment_max(values: Tensor, ids: Tensor, num_segments: int) -> Tensor:
    """Max of rows that share an id: the dynamic max-pooling of FSD Sec. 3.3.1.

    values: [N, C] float; ids: [N] int64 in [0, S); returns [S, C] with 0 for empty segments.
    Backward: the gradient of each (segment, channel) goes to exactly one row, the lowest-index row
    that attains the max (ties are not split).
    """
    return _SegmentMax.apply(values, ids, int(num_segments))


def segment_sum(values: Tensor, ids: Tensor, num_segments: int) -> Tensor:
    """Sum of rows that share an id. values: [N, C] float; ids: [N] int64; returns [S, C]."""
    out = values.new_zeros((int(num_segments),) + tuple(values.shape[1:]))  # [S, C]
    return out.index_add(0, ids, values)


def segment_count(ids: Tensor, num_segments: int) -> Tensor:
    """Number of rows per id. ids: [N] int64 in [0, S); returns [S] int64."""
    return torch.bincount(ids, minlength=int(num_segments))[: int(num_segments)]


def segment_mean(values: Tensor, ids: Tensor, num_segments: int) -> Tensor:
    """Mean of rows that share an id (index_add + bincount). values: [N, C]; returns [S, C], 0 if empty."""
    total = segment_sum(values, ids, num_segments)  # [S, C]
    count = segment_count(ids, num_segments).clamp_(min=1).to(values.dtype)  # [S]
    return total / count.view((-1,) + (1,) * (values.dim() - 1))


def broadcast(pooled: Tensor, ids: Tensor) -> Tensor:
    """Send each segment's row back to its members: the dynamic broadcast of FSD Sec. 3.3.1.

    pooled: [S, C]; ids: [N] int64 in [0, S); returns [N, C] (index_select, fast backward).
    """
    return pooled.index_select(0, ids)


def unique_ids(keys: Tensor) -> tuple[Tensor, int, Tensor]:
    """Dense segment ids for int64 keys.

    keys: [N] int64; returns (inverse [N] int64 in [0, U), U, sorted unique keys [U] int64).
    Reading U is a host sync on accelerators (it is the size of the output).
    """
    uniq, inverse = torch.unique(keys, sorted=True, return_inverse=True)
    return inverse.view(-1), int(uniq.numel()), uniq
