"""Instance Point Grouping (FSD Sec. 3.2): class-aware foreground, voted centres, CCL per sample.

For each class: foreground points by score (training: top-k warm-up, then threshold plus a decaying
buffer, as the official code), voted centres = xyz + the class's decoded offset, votes pre-voxelized
into the class's BEV cell (cells with too few votes are discarded), connected components of the cell
means under the class's link distance, per sample. A group key is (class, sample, component): a group
never spans two samples. Caps bound the foreground points per class per frame and groups per frame.
"""

from __future__ import annotations

import torch
from torch import Tensor

from fsd.config import GroupingConfig
from fsd.model.types import Groups
from fsd.ops.boxes import spread_order
from fsd.ops.ccl import connected_components
from fsd.ops.runs import first_index_per_sample, pack_keys, rank_within
from fsd.ops.segment import segment_count, segment_mean, unique_ids

#: Points per voxel the "voxel" foreground cap tries, largest first.
VOXEL_CAP_STEPS = (64, 32, 16, 8, 4, 2, 1)


def thin_by_voxel(
    idx: Tensor, sample: Tensor, voxel: Tensor, first: Tensor, cap: int, fixed_k: int = 0
) -> Tensor:
    """Foreground candidates idx [P] (sample [P], voxel [P] of each) thinned to at most k per voxel: k = fixed_k
    when it is > 0, else k per sample the largest of VOXEL_CAP_STEPS whose survivors fit the cap (else 1).
    Points are ranked inside their voxel by a fixed hash of their index within the sample (first [S]: each
    sample's first point index), so a frame keeps the same points alone or in a batch. Returns the kept
    candidates, in their order."""
    # rank inside the voxel by hash: one sort of the unique int64 key (voxel, hash); voxel ids are < 2^31
    order = torch.argsort(voxel * (1 << 32) + spread_order(idx - first[sample]))  # [P]
    _, counts = torch.unique_consecutive(voxel[order], return_counts=True)  # [U] points per voxel
    starts = torch.cumsum(counts, 0) - counts  # [U]
    rank = torch.empty_like(order)
    rank[order] = torch.arange(len(order), device=idx.device) - torch.repeat_interleave(starts, counts)  # [P]
    if fixed_k > 0:
        return idx[rank < fixed_k]
    voxel_sample = sample[order[starts]]  # [U]
    num_samples = len(first)
    k = torch.ones(num_samples, dtype=torch.long, device=idx.device)  # [S]
    for step in reversed(VOXEL_CAP_STEPS):  # ascending: the last k that fits wins
        kept = torch.zeros(num_samples, dtype=torch.long, device=idx.device)
        kept.index_add_(0, voxel_sample, counts.clamp(max=step))  # [S] survivors at k = step
        k = torch.where(kept <= cap, step, k)
    return idx[rank < k[sample]]


def foreground_mask(
    scores: Tensor,
    batch_idx: Tensor,
    cls: int,
    cfg: GroupingConfig,
    step: int | None,
    point_voxel: Tensor | None = None,
    sample_first: Tensor | None = None,
) -> Tensor:
    """Indices [P] int64 of the foreground points of one class, from sigmoid scores [N].

    At most `max_fg_per_class` per sample are kept: the highest-scoring ones, after a per-voxel thinning when
    cfg.fg_cap is "voxel" (point_voxel [N]: each point's voxel id, required then; sample_first [S]: each
    sample's first point index, computed when not given).
    """
    if step is not None and step < cfg.warmup_steps:
        k = min(cfg.warmup_topk[cls], len(scores))
        idx = torch.topk(scores, k).indices
    else:
        buffer = 0.0
        if step is not None and cfg.buffer_steps > 0:
            buffer = cfg.buffer * max(0.0, 1.0 - (step - cfg.warmup_steps) / cfg.buffer_steps)
        idx = torch.nonzero(scores > cfg.score_thresh[cls] + buffer).flatten()
    cap = cfg.max_fg_per_class
    if cfg.fg_cap == "voxel" and (len(idx) > cap or cfg.fg_voxel_k > 0):
        if point_voxel is None:
            raise ValueError('fg_cap "voxel" needs the points\' voxel ids')
        first = sample_first if sample_first is not None else first_index_per_sample(batch_idx)
        idx = thin_by_voxel(idx, batch_idx[idx], point_voxel[idx], first, cap, cfg.fg_voxel_k)
    if len(idx) > cap:
        # the `cap` highest scores of each sample: one top-k per sample over its own candidates (in index
        # order), so a frame keeps the same points alone or in a batch; cheaper than ranking every candidate
        sample = batch_idx[idx]
        parts = []
        for s in torch.unique(sample):
            own = idx[sample == s]
            if len(own) > cap:
                own = own[torch.topk(scores[own], cap, sorted=False).indices]
            parts.append(own)
        idx = torch.cat(parts)
    return torch.sort(idx).values


def group_class_points(
    voted: Tensor, batch_idx: Tensor, cell: float, link: float, min_votes: int
) -> tuple[Tensor, Tensor, int]:
    """Cluster the votes of one class: keep mask [P] bool, component id [P_kept] int64, count."""
    device = voted.device
    # cells relative to +-2^21 cells; votes are bounded by clamping (a vote 2^21 cells away is meaningless)
    cxy = (torch.floor(voted[:, :2] / cell).long() + (1 << 21)).clamp_(0, (1 << 22) - 1)  # [P, 2]
    cell_key = pack_keys([(batch_idx, 19), (cxy[:, 0], 22), (cxy[:, 1], 22)], check=False)  # [P]
    cell_id, num_cells, _ = unique_ids(cell_key)
    count = segment_count(cell_id, num_cells)  # [Ccell]
    keep = count[cell_id] >= min_votes  # [P]
    if not bool(keep.any()):
        keep = torch.ones_like(keep)
    cell_id, num_cells, _ = unique_ids(cell_key[keep])
    cell_xy = segment_mean(voted[keep][:, :2], cell_id, num_cells)  # [Ccell, 2]
    cell_batch = torch.zeros(num_cells, dtype=torch.long, device=device)
    cell_batch[cell_id] = batch_idx[keep]
    comp, num_comp = connected_components(cell_xy, cell_batch, link)  # [Ccell]
    return keep, comp[cell_id], num_comp


def group_points(
    xyz: Tensor,
    batch_idx: Tensor,
    scores: Tensor,
    offsets: Tensor,
    cfg: GroupingConfig,
    step: int | None,
    point_voxel: Tensor | None = None,
) -> Groups:
    """Class-aware groups from points xyz [N, 3], class scores [N, K] (probabilities), offsets [N, K, 3].

    When a frame has more than `max_groups` groups, the largest ones (cap_by "size") or those with the highest
    mean foreground score (cap_by "score") are kept. point_voxel [N] (each point's voxel id) is needed by
    cfg.fg_cap "voxel".
    """
    device = xyz.device
    scores = scores.detach()
    offsets = offsets.detach()
    idx_parts, comp_parts, cls_parts, voted_parts, score_parts = [], [], [], [], []
    comp_offset = 0
    first = first_index_per_sample(batch_idx) if cfg.fg_cap == "voxel" and len(batch_idx) else None
    for c in range(scores.shape[1]):
        fg = foreground_mask(scores[:, c], batch_idx, c, cfg, step, point_voxel, first)  # [P_c]
        if len(fg) == 0:
            continue
        voted = xyz[fg] + offsets[fg, c]  # [P_c, 3]
        keep, comp, num_comp = group_class_points(
            voted, batch_idx[fg], cfg.cluster_cell[c], cfg.link_dist[c], cfg.min_votes_per_cell
        )
        idx_parts.append(fg[keep])
        voted_parts.append(voted[keep])
        score_parts.append(scores[fg[keep], c])
        comp_parts.append(comp + comp_offset)
        cls_parts.append(torch.full((num_comp,), c, dtype=torch.long, device=device))
        comp_offset += num_comp
    if not idx_parts:
        return _empty_groups(xyz)
    point_idx = torch.cat(idx_parts)  # [P]
    point_to_group = torch.cat(comp_parts)  # [P]
    voted = torch.cat(voted_parts)  # [P, 3]
    group_class = torch.cat(cls_parts)  # [G]
    num_groups = comp_offset
    group_batch = torch.zeros(num_groups, dtype=torch.long, device=device)
    group_batch[point_to_group] = batch_idx[point_idx]
    if cfg.cap_by == "score":
        rank_by = segment_mean(torch.cat(score_parts)[:, None], point_to_group, num_groups)[:, 0]  # [G]
    else:
        rank_by = segment_count(point_to_group, num_groups).float()  # [G]
    big = None
    if any(n > 1 for n in cfg.min_group_points):
        least = torch.tensor(cfg.min_group_points, device=device)[group_class]  # [G]
        big = segment_count(point_to_group, num_groups) >= least  # [G]
        rank_by = torch.where(big, rank_by, -torch.inf)  # the cap ranks the large-enough groups first
    keep_group = rank_within(group_batch, rank_by) < cfg.max_groups  # [G]
    if big is not None:
        keep_group &= big
    if not bool(keep_group.all()):
        new_id = torch.cumsum(keep_group.long(), 0) - 1  # [G]
        keep_point = keep_group[point_to_group]
        point_idx, voted = point_idx[keep_point], voted[keep_point]
        point_to_group = new_id[point_to_group[keep_point]]
        group_class, group_batch = group_class[keep_group], group_batch[keep_group]
        num_groups = int(keep_group.sum())
    center = segment_mean(voted, point_to_group, num_groups)  # [G, 3]
    return Groups(point_idx, point_to_group, voted, num_groups, group_class, group_batch, center)


def _empty_groups(xyz: Tensor) -> Groups:
    long0 = torch.zeros(0, dtype=torch.long, device=xyz.device)
    return Groups(long0, long0, xyz.new_zeros(0, 3), 0, long0, long0, xyz.new_zeros(0, 3))
