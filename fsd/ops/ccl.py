"""Connected-components labelling of voted centres: the instance grouping of FSD Sec. 3.2.

Two points i, j are linked iff ``group[i] == group[j]`` and their euclidean distance is strictly below
``radius`` (the distance test is done in float64: ``sum((x_i - x_j)^2) < radius^2``). Components are
labelled 0..C-1 in order of their first (lowest-index) point, so both backends give identical labels.

Backends (reference/cpu_ops.md Sec. 2): ``scipy`` (cKDTree.query_pairs + csgraph, fastest on CPU) and
``torch`` (grid hash with cell = radius, half-neighbourhood candidate pairs, min-label hooking with
pointer jumping; O(N) expected, never an N x N matrix, runs on any device).
"""

from __future__ import annotations

import itertools
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from fsd.ops.runs import expand_ranges

#: Upper bound on candidate pairs expanded at once by the torch backend (bounds its peak memory).
MAX_CANDIDATES_PER_CHUNK = 4_000_000


def connected_components(
    xy: Tensor,
    group: Tensor,
    radius: float,
    method: Literal["auto", "scipy", "torch"] = "auto",
) -> tuple[Tensor, int]:
    """Connected components of the radius graph restricted to equal groups.

    xy: [N, D] float (D = 2 or 3) metres; group: [N] int64; radius: metres (strict ``<``).
    Returns (labels [N] int64 in [0, C) on xy's device, C). "auto" uses scipy for CPU tensors and
    torch otherwise. Host syncs: the torch backend reads pair counts and a convergence flag per round.
    """
    if xy.dim() != 2 or xy.shape[1] not in (2, 3):
        raise ValueError(f"xy must be [N, 2] or [N, 3], got {tuple(xy.shape)}")
    if method == "auto":
        method = "scipy" if xy.device.type == "cpu" else "torch"
    num = xy.shape[0]
    if num == 0:
        return torch.zeros(0, dtype=torch.int64, device=xy.device), 0
    if method == "scipy":
        return _ccl_scipy(xy, group, float(radius))
    if method == "torch":
        return _ccl_torch(xy, group, float(radius))
    raise ValueError(f"unknown method {method!r}")


def _relabel_by_root(root: Tensor) -> tuple[Tensor, int]:
    """Turn root ids (the minimum index of each component) into labels numbered by first occurrence."""
    num = root.shape[0]
    is_root = root == torch.arange(num, device=root.device)  # [N]
    rank = torch.cumsum(is_root.to(torch.int64), 0) - 1  # [N]
    return rank.index_select(0, root), int(is_root.sum())


def _ccl_scipy(xy: Tensor, group: Tensor, radius: float) -> tuple[Tensor, int]:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components as cc
    from scipy.spatial import cKDTree

    pts = xy.detach().cpu().to(torch.float64).numpy()  # [N, D]
    grp = group.detach().cpu().numpy().astype(np.int64)  # [N]
    num = len(pts)
    if radius <= 0:
        return torch.arange(num, device=xy.device), num
    # Separate groups with an extra coordinate 4 r apart per group: within a group it is identical
    # (adds exactly 0 to distances), across groups it is >= 4 r, so no cross-group pair is reported.
    _, dense_grp = np.unique(grp, return_inverse=True)
    lifted = np.concatenate([pts, (dense_grp.astype(np.float64) * 4.0 * radius)[:, None]], axis=1)  # [N, D+1]
    pairs = cKDTree(lifted).query_pairs(radius * (1 + 1e-9), output_type="ndarray")  # [P, 2]
    if len(pairs):
        d2 = ((pts[pairs[:, 0]] - pts[pairs[:, 1]]) ** 2).sum(axis=1)
        keep = (d2 < radius * radius) & (grp[pairs[:, 0]] == grp[pairs[:, 1]])
        pairs = pairs[keep]
    graph = coo_matrix((np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(num, num))
    _, comp = cc(graph, directed=False)
    # Root of each component = its lowest index.
    root_of_comp = np.full(comp.max() + 1, num, dtype=np.int64)
    np.minimum.at(root_of_comp, comp, np.arange(num, dtype=np.int64))
    root = torch.from_numpy(root_of_comp[comp])
    labels, count = _relabel_by_root(root)
    return labels.to(xy.device), count


def _neighbour_offsets(dim: int) -> list[tuple[int, ...]]:
    """Half of the 3^D - 1 neighbour cell offsets (the lexicographically positive ones)."""
    return [o for o in itertools.product((-1, 0, 1), repeat=dim) if o > (0,) * dim]


def _ccl_torch(xy: Tensor, group: Tensor, radius: float) -> tuple[Tensor, int]:
    device = xy.device
    num, dim = xy.shape
    pts = xy.detach().to(torch.float64)  # [N, D]
    arange = torch.arange(num, device=device)
    if radius <= 0:
        return arange.clone(), num
    # Grid hash: cell = radius, so every linked pair sits in the same or an adjacent cell.
    cell = torch.floor(pts / radius).to(torch.int64)  # [N, D]
    cell = cell - cell.min(dim=0).values + 1  # >= 1, leaves room for the -1 offset
    extent = (cell.max(dim=0).values + 2).tolist()  # cells per axis incl. padding
    _, dense_grp = torch.unique(group, return_inverse=True)  # [N]
    strides = [1] * dim
    for axis in range(dim - 2, -1, -1):
        strides[axis] = strides[axis + 1] * int(extent[axis + 1])
    group_stride = strides[0] * int(extent[0])
    if group_stride * (int(dense_grp.max()) + 1) >= 2**62:
        raise ValueError("grid hash overflows int64: radius too small for the coordinate spread")
    stride_t = torch.tensor(strides, dtype=torch.int64, device=device)  # [D]
    key = dense_grp * group_stride + (cell * stride_t).sum(dim=1)  # [N]
    sorted_key, order = torch.sort(key)  # [N]
    sorted_pts = pts.index_select(0, order)  # [N, D]
    pos = torch.arange(num, device=device)

    edges_a: list[Tensor] = []
    edges_b: list[Tensor] = []
    r2 = radius * radius
    offsets = [(0,) * dim] + _neighbour_offsets(dim)
    for offset in offsets:
        delta = sum(o * s for o, s in zip(offset, strides, strict=True))
        target = sorted_key + delta  # [N]
        if delta == 0:
            start = pos + 1  # same cell: only later points, each pair once
        else:
            start = torch.searchsorted(sorted_key, target, side="left")
        stop = torch.searchsorted(sorted_key, target, side="right")
        count = (stop - start).clamp_(min=0)  # [N]
        _expand_pairs(start, count, sorted_pts, r2, edges_a, edges_b)

    if edges_a:
        a = order.index_select(0, torch.cat(edges_a))  # [E] original indices
        b = order.index_select(0, torch.cat(edges_b))  # [E]
    else:
        a = b = torch.zeros(0, dtype=torch.int64, device=device)
    root = _hook_and_jump(arange.clone(), a, b)
    return _relabel_by_root(root)


def _expand_pairs(
    start: Tensor, count: Tensor, sorted_pts: Tensor, r2: float, out_a: list[Tensor], out_b: list[Tensor]
) -> None:
    """Expand query i x candidates [start_i, start_i + count_i) in chunks and keep pairs closer than r."""
    if int(count.sum()) == 0:
        return
    for query, cand in expand_ranges(start, count, MAX_CANDIDATES_PER_CHUNK):
        diff = sorted_pts.index_select(0, query) - sorted_pts.index_select(0, cand)  # [P, D]
        keep = (diff * diff).sum(dim=1) < r2  # [P]
        out_a.append(query[keep])
        out_b.append(cand[keep])


def _hook_and_jump(parent: Tensor, a: Tensor, b: Tensor) -> Tensor:
    """Min-label hooking (scatter amin of the smaller root onto the larger) + pointer jumping.

    parent: [N] int64 initialised to arange; a, b: [E] int64 edges. Returns the root (the minimum
    index) of every node's component. Invariant: parent[x] <= x, so the pointers form a forest.
    """
    if a.numel() == 0:
        return parent
    while True:
        pa = parent.index_select(0, a)  # [E]
        pb = parent.index_select(0, b)  # [E]
        lo = torch.minimum(pa, pb)
        hi = torch.maximum(pa, pb)
        new = parent.scatter_reduce(0, hi, lo, reduce="amin", include_self=True)  # [N]
        while True:  # pointer jumping until every node points at a root
            jumped = new.index_select(0, new)
            if torch.equal(jumped, new):
                break
            new = jumped
        if torch.equal(new, parent):
            return parent
        parent = new
