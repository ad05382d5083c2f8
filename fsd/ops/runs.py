"""Sorted runs of integer keys: overflow-checked key packing, ranks within runs, chunked range expansion.

One home for the small index tricks every stage uses: packing several small non-negative integer fields
(sample, cell x, cell y, ...) into one int64 key so one sort or unique replaces a `unique(dim=0)` (50x
slower on CPU, reference/cpu_ops.md), ranking elements within equal-key runs, and expanding per-query
candidate ranges [start_i, start_i + count_i) into (query, candidate) pairs in memory-bounded chunks.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import torch
from torch import Tensor


def pack_keys(fields: Sequence[tuple[Tensor, int]], check: bool = True) -> Tensor:
    """One int64 key [N] from fields [(values [N] int64, bits), ...], most significant first.

    The bit widths must sum to at most 63. With check=True every field is verified to lie in [0, 2^bits)
    (one host sync); a field out of range raises ValueError instead of silently colliding with another key.
    Use check=False only where the caller bounds the fields itself.
    """
    total = sum(bits for _, bits in fields)
    if total > 63:
        raise ValueError(f"key fields need {total} bits; at most 63 fit in an int64")
    key: Tensor | None = None
    for i, (values, bits) in enumerate(fields):
        if check and values.numel():
            lo, hi = int(values.min()), int(values.max())
            if lo < 0 or hi >= (1 << bits):
                raise ValueError(f"key field {i} spans [{lo}, {hi}], outside [0, 2^{bits})")
        key = values if key is None else (key << bits) + values
    if key is None:
        raise ValueError("pack_keys needs at least one field")
    return key


def first_index_per_sample(batch_idx: Tensor) -> Tensor:
    """[S] the index of each sample's first point, for batch_idx [N] (S = max + 1; a sample without points: N)."""
    first = torch.full((int(batch_idx.max()) + 1,), len(batch_idx), dtype=torch.long, device=batch_idx.device)
    return first.scatter_reduce_(0, batch_idx, torch.arange(len(batch_idx), device=batch_idx.device), "amin")


def rank_in_runs(sorted_keys: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """For non-decreasing keys [N]: run id [N], rank inside the run [N] (0-based), run lengths [R]."""
    _, run_id, counts = torch.unique_consecutive(sorted_keys, return_inverse=True, return_counts=True)
    starts = torch.cumsum(counts, 0) - counts  # [R]
    rank = torch.arange(len(sorted_keys), device=sorted_keys.device) - starts[run_id]  # [N]
    return run_id, rank, counts


def rank_within(keys: Tensor, scores: Tensor) -> Tensor:
    """Rank [N] of each element by descending score among elements with the same key [N] (ties: by index)."""
    if len(keys) == 0:
        return keys.clone()
    order = torch.argsort(scores, descending=True, stable=True)
    order = order[torch.argsort(keys[order], stable=True)]  # [N] by key, then score desc
    _, rank_sorted, _ = rank_in_runs(keys[order])
    rank = torch.empty_like(rank_sorted)
    rank[order] = rank_sorted
    return rank


def expand_ranges(start: Tensor, count: Tensor, chunk: int) -> Iterator[tuple[Tensor, Tensor]]:
    """(query [P], candidate [P]) for every query i and candidate in [start_i, start_i + count_i).

    Yields chunks of about `chunk` pairs (a chunk always holds at least one whole query), in query order,
    so callers can filter each chunk before the next is built. start, count: [Q] int64, count >= 0.
    """
    num = count.shape[0]
    if num == 0:
        return
    device = start.device
    cum = torch.cumsum(count, 0)  # [Q]
    first = 0
    while first < num:
        base = int(cum[first - 1]) if first > 0 else 0
        last = max(int(torch.searchsorted(cum, base + chunk, side="right")), first + 1)
        cnt = count[first:last]
        n_pairs = int(cnt.sum())
        if n_pairs > 0:
            query = torch.repeat_interleave(torch.arange(first, last, device=device), cnt)  # [P]
            seg_start = torch.cumsum(cnt, 0) - cnt  # [q]
            within = torch.arange(n_pairs, device=device) - torch.repeat_interleave(seg_start, cnt)  # [P]
            yield query, start.index_select(0, query) + within
        first = last
