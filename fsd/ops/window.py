"""Window partition and token grouping for SST-style sparse regional attention (SST, used by FSD Sec. 3.1).

Non-empty voxels are assigned to BEV windows (optionally shifted by half a window). Attention runs
inside groups of tokens: either one padded bucket per window (token-count buckets with key-padding
masks, as SST) or equal-size "flat" groups cut from the window-sorted sequence of each sample.
Every group belongs to one sample, so a frame's result does not depend on the rest of the batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from fsd.ops.runs import pack_keys, rank_in_runs


@dataclass(frozen=True)
class WindowPartition:
    """window_key [V] int64 (sample-aware window id); in_window_xy [V, 2] int64 voxel offset in the window;
    window_xy [V, 2] int64 window index (x, y)."""

    window_key: Tensor
    in_window_xy: Tensor
    window_xy: Tensor


@dataclass(frozen=True)
class TokenGroups:
    """Attention groups over V tokens.

    index: [G, L] int64 token index, padding entries point at V (an extra zero row);
    valid_mask: [G, L] bool, True for real tokens. Each real token appears in exactly one group.
    """

    index: Tensor
    valid_mask: Tensor


def window_partition(voxel_coords: Tensor, window: tuple[int, int], shifted: bool) -> WindowPartition:
    """Assign voxels [V, 4] (batch, ix, iy, iz) int64 to BEV windows of `window` voxels."""
    wx, wy = window
    sx, sy = (wx // 2, wy // 2) if shifted else (0, 0)
    gx = voxel_coords[:, 1] + sx  # [V]
    gy = voxel_coords[:, 2] + sy  # [V]
    win_x = torch.div(gx, wx, rounding_mode="floor")
    win_y = torch.div(gy, wy, rounding_mode="floor")
    key = pack_keys([(voxel_coords[:, 0], 23), (win_x, 20), (win_y, 20)], check=False)  # [V]
    # unchecked: voxel coordinates are non-negative grid indices, and a 2^20-window axis is ~4000 km
    in_xy = torch.stack([gx - win_x * wx, gy - win_y * wy], dim=1)  # [V, 2]
    return WindowPartition(window_key=key, in_window_xy=in_xy, window_xy=torch.stack([win_x, win_y], dim=1))


def bucket_groups(partition: WindowPartition, buckets: tuple[int, ...]) -> list[TokenGroups]:
    """One padded group per window, batched by token-count bucket; windows above max(buckets) are split.

    Returns one TokenGroups per non-empty bucket, in bucket order. Nothing is dropped.
    """
    key = partition.window_key
    num_tokens = len(key)
    device = key.device
    if num_tokens == 0:
        return []
    order = torch.argsort(key, stable=True)  # [V]
    run_id, rank, counts = rank_in_runs(key[order])
    max_len = buckets[-1]
    # split long windows into chunks of max_len: a (window, chunk) pair is one group
    chunk = torch.div(rank, max_len, rounding_mode="floor")  # [V]
    sub_key = run_id * (int(counts.max()) // max_len + 1) + chunk  # [V], monotone in sorted order
    sub_run, sub_rank, sub_counts = rank_in_runs(sub_key)
    bucket_len = torch.tensor(buckets, device=device)
    group_bucket = torch.searchsorted(bucket_len, sub_counts)  # [R'] smallest bucket >= count
    out: list[TokenGroups] = []
    for b, length in enumerate(buckets):
        groups_in_b = torch.nonzero(group_bucket == b).flatten()  # [Gb]
        if len(groups_in_b) == 0:
            continue
        slot = torch.full((int(sub_counts.numel()),), -1, dtype=torch.long, device=device)
        slot[groups_in_b] = torch.arange(len(groups_in_b), device=device)
        token_slot = slot[sub_run]  # [V] group slot in this bucket or -1
        sel = token_slot >= 0
        index = torch.full((len(groups_in_b), length), num_tokens, dtype=torch.long, device=device)
        index[token_slot[sel], sub_rank[sel]] = order[sel]  # [Gb, L]
        out.append(TokenGroups(index=index, valid_mask=index < num_tokens))
    return out


def flat_groups(
    partition: WindowPartition, batch_idx: Tensor, group_size: int, y_major: bool, block: int = 0
) -> TokenGroups:
    """Equal-size groups cut from window-sorted token sequences (FlatFormer-style).

    Tokens are sorted by (window, in-window raster; x- or y-major). block 0: each sample's whole sequence is
    cut into groups of `group_size`, so one voxel more or less anywhere shifts every later cut (a cloud
    lifted by 1 cm, which lets 17 ground voxels into range, changed the features of every voxel). block k:
    the sequence of each block of k x k windows is cut on its own, so a change moves the groups of its block
    only. Only a sequence's last group is padded.
    """
    key = partition.window_key
    num_tokens = len(key)
    device = key.device
    if num_tokens == 0:
        empty = torch.zeros((0, group_size), dtype=torch.long, device=device)
        return TokenGroups(index=empty, valid_mask=empty.bool())
    a, b = partition.in_window_xy[:, 0], partition.in_window_xy[:, 1]
    raster = (b << 10) + a if y_major else (a << 10) + b  # [V]
    by_raster = torch.argsort(raster, stable=True)  # [V]
    order = by_raster[torch.argsort(key[by_raster], stable=True)]  # [V]; key holds the batch first
    if block > 0:
        bxy = torch.div(partition.window_xy, block, rounding_mode="floor")  # [V, 2] block of each token
        block_key = pack_keys([(batch_idx, 23), (bxy[:, 0], 20), (bxy[:, 1], 20)], check=False)  # [V]
        order = order[torch.argsort(block_key[order], stable=True)]  # blocks, then windows, then raster
        sequence = block_key[order]  # [V] non-decreasing: one sequence per (sample, block)
    else:
        sequence = batch_idx[order]  # [V] non-decreasing: one sequence per sample
    _, rank, counts = rank_in_runs(sequence)
    groups_per_seq = torch.div(counts + group_size - 1, group_size, rounding_mode="floor")  # [S]
    group_offset = torch.cumsum(groups_per_seq, 0) - groups_per_seq  # [S]
    _, seq_run = torch.unique_consecutive(sequence, return_inverse=True)
    gid = group_offset[seq_run] + torch.div(rank, group_size, rounding_mode="floor")  # [V]
    index = torch.full((int(groups_per_seq.sum()), group_size), num_tokens, dtype=torch.long, device=device)
    index[gid, rank % group_size] = order  # [G, L]
    return TokenGroups(index=index, valid_mask=index < num_tokens)


def split_by_length(groups: TokenGroups, lengths: tuple[int, ...] = (8, 16, 32)) -> list[TokenGroups]:
    """Flat groups [G, L] regrouped by how many real tokens they hold: one TokenGroups per length class, each
    cut to the shortest of ``lengths`` (or L) that holds its groups' tokens.

    Real tokens fill a flat group from its first column, so cutting padding columns off changes nothing that
    attention computes (padding keys are masked anyway), only the padded work: with groups cut per window,
    most groups are a window's few voxels in a row of 64.
    """
    count = groups.valid_mask.sum(dim=1)  # [G]
    full = groups.index.shape[1]
    out = []
    lower = 0
    for length in (*(n for n in sorted(lengths) if n < full), full):
        sel = torch.nonzero((count > lower) & (count <= length)).flatten()
        if len(sel):
            out.append(TokenGroups(groups.index[sel, :length], groups.valid_mask[sel, :length]))
        lower = length
    return out
