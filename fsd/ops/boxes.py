"""Box geometry: corners, points-in-boxes, rotated IoU and NMS (FSD Sec. 3.4 group correction, Sec. 4 NMS).

Boxes are ``(x, y, z, l, w, h, yaw)`` [M, 7]: gravity centre, ``l`` along the heading, yaw counter-
clockwise from +x. Points-in-box tests are inclusive (``|dx| <= l/2`` etc. in the box frame), which
reproduces the point counts stored with KITTI / AV2 labels. Geometry is computed in float64 and the
results are cast back to the input dtype; the device always comes from the inputs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from fsd.ops.runs import expand_ranges, first_index_per_sample

#: Boxes per chunk in the dense points-in-boxes mask.
MASK_BOX_CHUNK = 64
#: Candidate (point, box) or (box, box) pairs processed at once.
PAIR_CHUNK = 1 << 20
#: Largest BEV occupancy grid (samples x cells) used to skip points far from every box; above it, no skipping.
MAX_OCCUPANCY_CELLS = 1 << 24
#: x-cells per half-width of a typical box's axis-aligned rectangle in points_in_boxes_pairs.
X_CELLS_PER_HALF_BOX = 4.0
#: y-quanta per x-cell width in points_in_boxes_pairs' integer sort key.
Y_QUANTA_PER_CELL = 64
#: With a per-box cap, candidates are first thinned by hash to about this many times the cap per box.
CAP_PREFILTER = 4


def box_corners_bev(boxes: Tensor) -> Tensor:
    """BEV corners of boxes [M, 7]: [M, 4, 2] counter-clockwise (front-left, rear-left, rear-right, front-right)."""
    half_l = boxes[:, 3:4] / 2  # [M, 1]
    half_w = boxes[:, 4:5] / 2
    local_x = torch.cat([half_l, -half_l, -half_l, half_l], dim=1)  # [M, 4]
    local_y = torch.cat([half_w, half_w, -half_w, -half_w], dim=1)  # [M, 4]
    cos = torch.cos(boxes[:, 6:7])
    sin = torch.sin(boxes[:, 6:7])
    x = boxes[:, 0:1] + local_x * cos - local_y * sin
    y = boxes[:, 1:2] + local_x * sin + local_y * cos
    return torch.stack([x, y], dim=2)  # [M, 4, 2]


def box_corners_3d(boxes: Tensor) -> Tensor:
    """3D corners of boxes [M, 7]: [M, 8, 3]; 0-3 bottom face (CCW seen from above), 4-7 top face."""
    bev = box_corners_bev(boxes)  # [M, 4, 2]
    z_lo = (boxes[:, 2:3] - boxes[:, 5:6] / 2).expand(-1, 4)  # [M, 4]
    z_hi = (boxes[:, 2:3] + boxes[:, 5:6] / 2).expand(-1, 4)
    bottom = torch.cat([bev, z_lo[..., None]], dim=2)  # [M, 4, 3]
    top = torch.cat([bev, z_hi[..., None]], dim=2)
    return torch.cat([bottom, top], dim=1)  # [M, 8, 3]


# ---------------------------------------------------------------------------------------------------
# Points in boxes


def _inside(points: Tensor, boxes: Tensor) -> Tensor:
    """Inclusive point-in-box test of aligned rows. points: [P, 3], boxes: [P, 7] (float64); returns [P] bool."""
    return _inside_offsets(
        points - boxes[:, :3], torch.cos(boxes[:, 6]), torch.sin(boxes[:, 6]), boxes[:, 3:6] / 2
    )


def _inside_offsets(d: Tensor, cos: Tensor, sin: Tensor, half: Tensor) -> Tensor:
    """The inclusive test of offsets d [P, 3] from box centres, given each row's box cos/sin [P], half size [P, 3]."""
    local_x = d[:, 0] * cos + d[:, 1] * sin
    local_y = -d[:, 0] * sin + d[:, 1] * cos
    return (local_x.abs() <= half[:, 0]) & (local_y.abs() <= half[:, 1]) & (d[:, 2].abs() <= half[:, 2])


def points_in_boxes_mask(points: Tensor, boxes: Tensor) -> Tensor:
    """Dense membership: [N, M] bool, True where point n lies in box m (inclusive). points: [N, 3+]."""
    pts = points[:, :3].to(torch.float64)  # [N, 3]
    bx = boxes.to(torch.float64)  # [M, 7]
    num_points, num_boxes = pts.shape[0], bx.shape[0]
    out = torch.zeros((num_points, num_boxes), dtype=torch.bool, device=points.device)  # [N, M]
    for first in range(0, num_boxes, MASK_BOX_CHUNK):
        chunk = bx[first : first + MASK_BOX_CHUNK]  # [m, 7]
        m = chunk.shape[0]
        p = pts[:, None, :].expand(-1, m, -1).reshape(-1, 3)  # [N m, 3]
        b = chunk[None].expand(num_points, -1, -1).reshape(-1, 7)  # [N m, 7]
        out[:, first : first + m] = _inside(p, b).view(num_points, m)
    return out


@dataclass(frozen=True)
class _PairGrid:
    """The BEV grid that points_in_boxes_pairs searches: float64 geometry, x-cells of width ``cell``.

    Per point [N]: ``pts`` (x, y, z), ``point_batch``, x-cell ``ix`` and y-cell ``iy``. Per box [M]: ``bx``,
    ``box_batch``, ``cos_b``/``sin_b``/``half`` (the inclusive test's parameters), the half extents ``hx``/``hy``
    of its axis-aligned bounding rectangle (+ margin), and the x-cells ``ix_lo..ix_hi`` that rectangle overlaps
    (clamped to the grid).
    """

    pts: Tensor
    point_batch: Tensor
    bx: Tensor
    box_batch: Tensor
    cos_b: Tensor
    sin_b: Tensor
    half: Tensor
    hx: Tensor
    hy: Tensor
    cell: float
    x0: float
    y0: float
    y_span: float
    x_cells: int
    y_cells: int
    ix: Tensor
    iy: Tensor
    ix_lo: Tensor
    ix_hi: Tensor
    num_samples: int


def _pair_grid(points: Tensor, point_batch: Tensor, boxes: Tensor, box_batch: Tensor) -> _PairGrid:
    """Lay the grid over non-empty points [N, 3+] and boxes [M, 7]: the cell width follows the boxes' sizes."""
    pts = points[:, :3].to(torch.float64)  # [N, 3]
    bx = boxes.to(torch.float64)  # [M, 7]
    point_batch = point_batch.to(torch.int64)
    box_batch = box_batch.to(torch.int64)
    cos_b, sin_b = torch.cos(bx[:, 6]), torch.sin(bx[:, 6])  # [M]
    half = bx[:, 3:6] / 2  # [M, 3]
    # half extents of each rotated box's axis-aligned bounding rectangle (+ margin): the search window
    hx = (half[:, 0] * cos_b).abs() + (half[:, 1] * sin_b).abs() + 1e-6  # [M]
    hy = (half[:, 0] * sin_b).abs() + (half[:, 1] * cos_b).abs() + 1e-6  # [M]
    # x-cell width (metres): a typical box spans ~2 * X_CELLS_PER_HALF_BOX + 1 cells, and each (box, x-cell) query
    # searches the y-extent of the rotated rectangle inside that cell's slab, so candidates hug the rectangle
    cell = max(float(hx.median()) / X_CELLS_PER_HALF_BOX, 1e-3)
    x0 = float(pts[:, 0].min())
    y0 = float(pts[:, 1].min())
    y_span = float(pts[:, 1].max()) - y0 + 1.0
    x_cells = int((float(pts[:, 0].max()) - x0) // cell) + 1
    ix = torch.floor((pts[:, 0] - x0) / cell).to(torch.int64)  # [N]
    y_cells = int(y_span // cell) + 1
    iy = torch.floor((pts[:, 1] - y0) / cell).to(torch.int64)  # [N]
    # For each box, the x-cells its rectangle overlaps (clamped to the occupied range).
    ix_lo = torch.floor((bx[:, 0] - hx - x0) / cell).to(torch.int64).clamp_(0, x_cells - 1)  # [M]
    ix_hi = torch.floor((bx[:, 0] + hx - x0) / cell).to(torch.int64).clamp_(0, x_cells - 1)  # [M]
    num_samples = int(torch.maximum(point_batch.max(), box_batch.max())) + 1
    return _PairGrid(
        pts, point_batch, bx, box_batch, cos_b, sin_b, half, hx, hy, cell, x0, y0, y_span, x_cells, y_cells,
        ix, iy, ix_lo, ix_hi, num_samples,
    )  # fmt: skip


def _near_points(g: _PairGrid) -> Tensor:
    """Phase 1, occupancy grid: indices [N'] of the points in BEV cells that some box's rectangle touches.

    Only those can be inside a box: the cells are marked in a small occupancy grid (batch, x-cell, y-cell)
    and just their points are sorted (most of a scene is far from boxes). Every point when the grid would
    exceed MAX_OCCUPANCY_CELLS.
    """
    if g.num_samples * g.x_cells * g.y_cells <= MAX_OCCUPANCY_CELLS:
        occupied = _box_cells(
            g.bx, g.hy, g.box_batch, g.ix_lo, g.ix_hi, g.y0, g.cell, g.x_cells, g.y_cells, g.num_samples
        )  # [S * X * Y] bool
        return torch.nonzero(occupied[(g.point_batch * g.x_cells + g.ix) * g.y_cells + g.iy]).flatten()
    return torch.arange(g.pts.shape[0], device=g.pts.device)


@dataclass(frozen=True)
class _SortedPoints:
    """The near points sorted by one integer key: (batch, x-cell) major, y in quanta of ``quantum`` minor.

    ``order`` [N'] maps a sorted position to its point index; ``sorted_key`` [N'] holds the keys.
    """

    sorted_key: Tensor
    order: Tensor
    quantum: float
    y_quanta: int
    key_dtype: torch.dtype


def _sort_points(g: _PairGrid, near: Tensor) -> _SortedPoints:
    """Phase 2a: sort the near points [N'] by their key.

    An integer sort is several times faster than a float64 one (int32 where the keys fit). The queries'
    y-ranges widen to whole quanta, so the candidates are a superset and the exact test decides.
    """
    quantum = g.cell / Y_QUANTA_PER_CELL
    y_quanta = int(g.y_span / quantum) + 2
    key_dtype = torch.int32 if g.num_samples * g.x_cells * y_quanta < (1 << 31) else torch.int64
    row = g.point_batch.index_select(0, near) * g.x_cells + g.ix.index_select(0, near)  # [N']
    yq = torch.floor((g.pts.index_select(0, near)[:, 1] - g.y0) / quantum).to(
        torch.int64
    )  # [N'] in [0, y_quanta)
    sorted_key, order = torch.sort((row * y_quanta + yq).to(key_dtype))
    order = near.index_select(0, order)  # sorted position -> point index
    return _SortedPoints(sorted_key, order, quantum, y_quanta, key_dtype)


def _box_queries(g: _PairGrid, s: _SortedPoints) -> tuple[Tensor, Tensor, Tensor]:
    """Phase 2b, sorted-key search: one query per (box, overlapped x-cell), its candidates a run of the sort.

    Each query searches the y-extent of the box's rotated rectangle within its x-cell's slab. Returns
    (q_box [Q] box of each query, start [Q] first sorted position, count [Q] candidates).
    """
    device = g.pts.device
    bx, x0, cell = g.bx, g.x0, g.cell
    outside_x = (bx[:, 0] + g.hx < x0) | (bx[:, 0] - g.hx - x0 >= g.x_cells * cell)  # [M]
    n_cells = torch.where(outside_x, 0, g.ix_hi - g.ix_lo + 1)  # [M]
    q_box = torch.repeat_interleave(torch.arange(bx.shape[0], device=device), n_cells)  # [Q] box per query
    q_first = torch.cumsum(n_cells, 0) - n_cells  # [M]
    q_cell = (
        g.ix_lo.index_select(0, q_box)
        + torch.arange(q_box.shape[0], device=device)
        - q_first.index_select(0, q_box)
    )  # [Q]
    q_row = g.box_batch.index_select(0, q_box) * g.x_cells + q_cell  # [Q]
    slab_x = x0 + q_cell.to(torch.float64) * cell  # [Q] left edge of the query's x-cell
    q_lo, q_hi = _slab_y_range(
        box_corners_bev(bx).index_select(0, q_box), slab_x - 1e-6, slab_x + cell + 1e-6
    )  # [Q] (lo > hi where the slab misses the rectangle: no candidates)
    lo_key = (q_row * s.y_quanta + _y_quantum(g, s, q_lo - 1e-6)).to(s.key_dtype)
    hi_key = (q_row * s.y_quanta + _y_quantum(g, s, q_hi + 1e-6)).to(s.key_dtype)
    start = torch.searchsorted(s.sorted_key, lo_key, side="left")  # [Q]
    stop = torch.searchsorted(s.sorted_key, hi_key, side="right")  # [Q]
    count = (stop - start).clamp_(min=0)  # [Q]
    return q_box, start, count


def _y_quantum(g: _PairGrid, s: _SortedPoints, y: Tensor) -> Tensor:
    """[Q] float64 -> the quantum holding y, clamped to the row (inf included)."""
    return torch.floor(((y - g.y0) / s.quantum).clamp(0.0, s.y_quanta - 1.0)).to(torch.int64)


@dataclass(frozen=True)
class _Candidates:
    """The (query, sorted position) candidate runs of phase 2, ready for the exact test.

    ``table`` [M, 8] holds each box's test parameters (centre, cos, sin, half size), gathered once per
    candidate; ``sorted_hash`` [N'] the spread_order hash of each sorted point (only with a per-box cap).
    """

    g: _PairGrid
    s: _SortedPoints
    q_box: Tensor
    start: Tensor
    count: Tensor
    table: Tensor
    sorted_hash: Tensor | None


def _candidates(g: _PairGrid, s: _SortedPoints, capped: bool) -> _Candidates:
    q_box, start, count = _box_queries(g, s)
    # each box's test parameters in one table, gathered once per candidate: centre (3), cos, sin, half size (3)
    table = torch.cat([g.bx[:, :3], g.cos_b[:, None], g.sin_b[:, None], g.half], dim=1)  # [M, 8]
    sorted_hash = None
    if capped:
        # a box keeps the cap points of smallest hash (of the index within the point's own sample, so a frame
        # keeps the same points in any batch); hashed once per point, in sorted order
        first = first_index_per_sample(g.point_batch)
        sorted_hash = spread_order(s.order - first.index_select(0, g.point_batch.index_select(0, s.order)))
    return _Candidates(g, s, q_box, start, count, table, sorted_hash)


def _inside_pairs(
    c: _Candidates, counts: Tensor, bound: Tensor | None
) -> tuple[Tensor, Tensor, Tensor | None]:
    """The exact test: the inside (point, box, hash) among the first counts [Q] candidates of each query.

    With bound [M], only candidates whose hash is below their box's bound are tested. The hashes are
    returned when the candidates carry them (a per-box cap), else None.
    """
    empty = torch.zeros(0, dtype=torch.int64, device=c.g.pts.device)
    point_parts: list[Tensor] = []
    box_parts: list[Tensor] = []
    hash_parts: list[Tensor] = []
    for local_q, cand_pos in expand_ranges(c.start, counts, PAIR_CHUNK):
        cand_box = c.q_box.index_select(0, local_q)  # [P]
        hashed = None
        if c.sorted_hash is not None:
            hashed = c.sorted_hash.index_select(0, cand_pos)  # [P]
            if bound is not None:
                sel = torch.nonzero(hashed < bound.index_select(0, cand_box)).flatten()
                cand_pos, cand_box, hashed = cand_pos[sel], cand_box[sel], hashed[sel]
        cand_point = c.s.order.index_select(0, cand_pos)  # [P]
        # the test of _inside, with each box's cos/sin/half size computed once per box; a candidate shares
        # its box's sample by construction (the sorted key's row holds the batch)
        par = c.table.index_select(0, cand_box)  # [P, 8]
        keep = _inside_offsets(
            c.g.pts.index_select(0, cand_point) - par[:, :3], par[:, 3], par[:, 4], par[:, 5:]
        )
        point_parts.append(cand_point[keep])
        box_parts.append(cand_box[keep])
        if hashed is not None:
            hash_parts.append(hashed[keep])
    if not point_parts:
        return empty, empty.clone(), (empty.clone() if c.sorted_hash is not None else None)
    hashes = torch.cat(hash_parts) if hash_parts else None
    return torch.cat(point_parts), torch.cat(box_parts), hashes


def _capped_pairs(c: _Candidates, cap: int) -> tuple[Tensor, Tensor]:
    """Phase 3, capped selection: each box's inside pairs of the cap smallest hashes (unsorted).

    Only the cap smallest hashes of each box's inside points matter. Test first just the candidates whose
    hash is below a per-box bound that about CAP_PREFILTER * cap of them pass: a box with at least cap
    inside points among those has its cap smallest among them (every inside point under the bound was
    tested), and any other box whose candidates the bound thinned is tested again in full.
    """
    num_boxes = c.g.bx.shape[0]
    device = c.g.pts.device
    box_cand = torch.zeros(num_boxes, dtype=torch.int64, device=device).index_add_(0, c.q_box, c.count)  # [M]
    bound = (
        ((CAP_PREFILTER * cap) * float(1 << 32) / box_cand.clamp(min=1).to(torch.float64))
        .clamp(max=2.0**32)
        .ceil()
        .to(torch.int64)
    )  # [M] hashes are < 2^32: a bound of 2^32 passes every candidate
    point_idx, box_idx, hashed = _inside_pairs(c, c.count, bound)
    assert hashed is not None
    thinned = bound < (1 << 32)  # [M]
    short = thinned & (torch.bincount(box_idx, minlength=num_boxes) < cap)  # [M]
    if bool(short.any()):
        redo = short.index_select(0, c.q_box)  # [Q]
        p2, b2, h2 = _inside_pairs(c, torch.where(redo, c.count, 0), None)
        assert h2 is not None
        stay = ~short.index_select(0, box_idx)
        point_idx = torch.cat([point_idx[stay], p2])
        box_idx = torch.cat([box_idx[stay], b2])
        hashed = torch.cat([hashed[stay], h2])
    per_box = torch.bincount(box_idx, minlength=num_boxes)  # [M]
    if point_idx.shape[0] > 0 and int(per_box.max()) > cap:
        point_idx, box_idx = _keep_lowest_ranks(point_idx, box_idx, hashed, per_box, cap)
    return point_idx, box_idx


def _keep_lowest_ranks(
    point_idx: Tensor, box_idx: Tensor, hashed: Tensor, per_box: Tensor, cap: int
) -> tuple[Tensor, Tensor]:
    """The pairs of the cap smallest hashes of each box, from pairs [P] of which per_box [M] fall in each box.

    Ranks within each box by the hash and keeps the lowest ranks, before the (box, point) sort, so that sort
    only sees the kept pairs. First drops the pairs above a per-box bound that about 2 * cap of its hashes
    pass; a box with fewer than cap survivors keeps all its pairs, so the cap smallest always survive and the
    result is the same as ranking every pair.
    """
    num_boxes = per_box.shape[0]
    bound = ((2 * cap) * float(1 << 32) / per_box.clamp(min=1).to(torch.float64)).clamp(max=2.0**32)
    keep = hashed.to(torch.float64) < bound.index_select(0, box_idx)  # [P]
    few = torch.bincount(box_idx[keep], minlength=num_boxes) < cap  # [M]
    keep |= few.index_select(0, box_idx)
    point_idx, box_idx, hashed = point_idx[keep], box_idx[keep], hashed[keep]
    per_box = torch.bincount(box_idx, minlength=num_boxes)  # [M]
    rank_order = torch.argsort(box_idx * (1 << 32) + hashed)  # keys are unique per pair
    box_start = torch.cumsum(per_box, 0) - per_box  # [M]
    rank = torch.empty_like(rank_order)
    rank[rank_order] = torch.arange(rank_order.shape[0], device=box_idx.device) - box_start.index_select(
        0, box_idx.index_select(0, rank_order)
    )
    keep = rank < cap
    return point_idx[keep], box_idx[keep]


def points_in_boxes_pairs(
    points: Tensor,
    point_batch: Tensor,
    boxes: Tensor,
    box_batch: Tensor,
    max_points_per_box: int | None = None,
) -> tuple[Tensor, Tensor]:
    """Sparse membership: every (point, box) pair with the point inside the box and the same batch index.

    points: [N, 3+] metres; point_batch: [N] int64; boxes: [M, 7]; box_batch: [M] int64.
    Returns (point_idx [P] int64, box_idx [P] int64) sorted by box, then point. With max_points_per_box,
    each box keeps that many of its points chosen by a fixed hash of the point's index within its sample
    (`spread_order`):
    deterministic, and spread over the whole box, where the first points by index would be one scan-line
    segment (LiDAR clouds are stored in beam/azimuth order). Never allocates N x M: points are
    sorted by (batch, x-cell, y) and each box searches the y-interval of its axis-aligned bounding rectangle in
    the x-cells it overlaps. Host syncs: candidate counts (for chunking).

    Phases: ``_near_points`` (occupancy grid), ``_sort_points`` and ``_box_queries`` (sorted-key search),
    ``_inside_pairs`` (the exact test) and, with a cap, ``_capped_pairs`` (capped selection).
    """
    device = points.device
    empty = torch.zeros(0, dtype=torch.int64, device=device)
    num_points, num_boxes = points.shape[0], boxes.shape[0]
    if num_points == 0 or num_boxes == 0:
        return empty, empty.clone()
    g = _pair_grid(points, point_batch, boxes, box_batch)
    near = _near_points(g)
    if near.shape[0] == 0:
        return empty, empty.clone()
    cap = None if max_points_per_box is None else int(max_points_per_box)
    c = _candidates(g, _sort_points(g, near), capped=cap is not None)
    if cap is None:
        point_idx, box_idx, _ = _inside_pairs(c, c.count, None)
    else:
        point_idx, box_idx = _capped_pairs(c, cap)
    if point_idx.shape[0] == 0:
        return empty, empty.clone()
    perm = torch.argsort(box_idx * num_points + point_idx)
    point_idx = point_idx.index_select(0, perm)
    box_idx = box_idx.index_select(0, perm)
    return point_idx, box_idx


def _slab_y_range(corners: Tensor, xa: Tensor, xb: Tensor) -> tuple[Tensor, Tensor]:
    """y-extent (lo [Q], hi [Q]) of convex quadrilaterals corners [Q, 4, 2] (in order) within the vertical slabs
    xa <= x <= xb [Q]: the extremes over the corners inside the slab and the edges' crossings of its two lines.
    lo > hi (inf, -inf) where a slab misses its quadrilateral."""
    x, y = corners[..., 0], corners[..., 1]  # [Q, 4]
    inf = torch.full_like(x, float("inf"))
    inside = (x >= xa[:, None]) & (x <= xb[:, None])  # [Q, 4]
    lo = torch.where(inside, y, inf).amin(dim=1)
    hi = torch.where(inside, y, -inf).amax(dim=1)
    x2, y2 = x.roll(-1, dims=1), y.roll(-1, dims=1)  # [Q, 4] the other end of each edge
    dx = x2 - x
    safe = torch.where(dx == 0, torch.ones_like(dx), dx)
    for line in (xa, xb):
        t = (line[:, None] - x) / safe  # [Q, 4] where the edge crosses x = line
        hit = (dx != 0) & (t >= 0) & (t <= 1)
        cross = y + t * (y2 - y)
        lo = torch.minimum(lo, torch.where(hit, cross, inf).amin(dim=1))
        hi = torch.maximum(hi, torch.where(hit, cross, -inf).amax(dim=1))
    return lo, hi


def _box_cells(
    bx: Tensor,
    hy: Tensor,
    box_batch: Tensor,
    lo_x: Tensor,
    hi_x: Tensor,
    y0: float,
    cell: float,
    x_cells: int,
    y_cells: int,
    num_samples: int,
) -> Tensor:
    """Flat occupancy [S * X * Y] bool of the BEV cells each box's axis-aligned rectangle touches.

    lo_x / hi_x [M] are each box's clamped x-cell range; its y range is y +- hy.
    """
    lo_y = torch.floor((bx[:, 1] - hy - y0) / cell).to(torch.int64).clamp(0, y_cells - 1)  # [M]
    hi_y = torch.floor((bx[:, 1] + hy - y0) / cell).to(torch.int64).clamp(0, y_cells - 1)
    nx, ny = hi_x - lo_x + 1, hi_y - lo_y + 1  # [M]
    n = nx * ny
    box = torch.repeat_interleave(torch.arange(len(bx), device=bx.device), n)  # [T]
    k = torch.arange(box.shape[0], device=bx.device) - (torch.cumsum(n, 0) - n).index_select(0, box)
    cx = lo_x.index_select(0, box) + k // ny.index_select(0, box)
    cy = lo_y.index_select(0, box) + k % ny.index_select(0, box)
    occupied = torch.zeros((num_samples, x_cells, y_cells), dtype=torch.bool, device=bx.device)
    occupied[box_batch.index_select(0, box), cx, cy] = True
    return occupied.flatten()


def spread_order(index: Tensor) -> Tensor:
    """A fixed pseudo-random permutation key in [0, 2^32) of int64 indices [P] (multiplicative hashing)."""
    return (index * 2654435761 + 40503) % (1 << 32)


def points_in_boxes(points: Tensor, boxes: Tensor) -> Tensor:
    """Index of the first (lowest-index) box that contains each point, else -1. points: [N, 3+]; returns [N] int64."""
    num_points, num_boxes = points.shape[0], boxes.shape[0]
    zeros_p = torch.zeros(num_points, dtype=torch.int64, device=points.device)
    zeros_b = torch.zeros(num_boxes, dtype=torch.int64, device=points.device)
    point_idx, box_idx = points_in_boxes_pairs(points, zeros_p, boxes, zeros_b)
    first = torch.full((num_points,), num_boxes, dtype=torch.int64, device=points.device)  # [N]
    first.scatter_reduce_(0, point_idx, box_idx, reduce="amin", include_self=True)
    return torch.where(first == num_boxes, -1, first)


# ---------------------------------------------------------------------------------------------------
# Rotated IoU


def _clip_polygon(poly: Tensor, count: Tensor, edge_start: Tensor, edge_dir: Tensor) -> tuple[Tensor, Tensor]:
    """One Sutherland-Hodgman step: keep the part of each polygon left of (inside) a directed edge.

    poly: [P, K, 2] vertices (first count[p] valid); count: [P] int64; edge_start, edge_dir: [P, 2].
    Returns the clipped polygons [P, 2K, 2] (compacted to the front) and their vertex counts [P].
    """
    num, k, _ = poly.shape
    idx = torch.arange(k, device=poly.device)
    valid = idx[None, :] < count[:, None]  # [P, K]
    nxt_idx = torch.where(idx[None, :] + 1 < count[:, None], idx[None, :] + 1, 0)  # [P, K]
    nxt = torch.gather(poly, 1, nxt_idx[..., None].expand(-1, -1, 2))  # [P, K, 2]

    def side(p: Tensor) -> Tensor:
        rel = p - edge_start[:, None, :]
        return edge_dir[:, None, 0] * rel[..., 1] - edge_dir[:, None, 1] * rel[..., 0]  # [P, K]

    s_cur = side(poly)
    s_nxt = side(nxt)
    in_cur = s_cur >= 0
    # Strict sign change only: a vertex on the line is emitted once (as itself), never duplicated.
    crossing = (((s_cur > 0) & (s_nxt < 0)) | ((s_cur < 0) & (s_nxt > 0))) & valid
    denom = torch.where(crossing, s_cur - s_nxt, torch.ones_like(s_cur))
    t = (s_cur / denom)[..., None]
    hit = poly + t * (nxt - poly)  # [P, K, 2]
    cand = torch.stack([poly, hit], dim=2).reshape(num, 2 * k, 2)  # [P, 2K, 2]
    keep = torch.stack([in_cur & valid, crossing], dim=2).reshape(num, 2 * k)  # [P, 2K]
    # Stable compaction: kept vertices first, in their original cyclic order.
    order = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)  # [P, 2K]
    out = torch.gather(cand, 1, order[..., None].expand(-1, -1, 2))
    return out, keep.sum(dim=1)


def _polygon_area(poly: Tensor, count: Tensor) -> Tensor:
    """Shoelace area of polygons [P, K, 2] with count[p] valid vertices; returns [P] (>= 0 for CCW)."""
    k = poly.shape[1]
    idx = torch.arange(k, device=poly.device)
    valid = idx[None, :] < count[:, None]
    nxt_idx = torch.where(idx[None, :] + 1 < count[:, None], idx[None, :] + 1, 0)
    nxt = torch.gather(poly, 1, nxt_idx[..., None].expand(-1, -1, 2))
    cross = poly[..., 0] * nxt[..., 1] - poly[..., 1] * nxt[..., 0]  # [P, K]
    return 0.5 * torch.where(valid, cross, torch.zeros_like(cross)).sum(dim=1)


def _bev_intersection_aligned(a: Tensor, b: Tensor) -> Tensor:
    """BEV intersection area of aligned box rows a, b: [P, 7] float64; returns [P]."""
    out = []
    for first in range(0, a.shape[0], PAIR_CHUNK // 8):
        ca = box_corners_bev(a[first : first + PAIR_CHUNK // 8])  # [p, 4, 2]
        cb = box_corners_bev(b[first : first + PAIR_CHUNK // 8])  # [p, 4, 2]
        poly = ca
        count = torch.full((ca.shape[0],), 4, dtype=torch.int64, device=a.device)
        for e in range(4):
            start = cb[:, e]
            direction = cb[:, (e + 1) % 4] - start
            poly, count = _clip_polygon(poly, count, start, direction)
            poly = poly[:, :16]  # a quad clipped by 4 half-planes has <= 8 vertices; 16 leaves slack
        out.append(_polygon_area(poly, count).clamp_(min=0.0))
    if not out:
        return a.new_zeros(0)
    return torch.cat(out)


def _z_overlap(a: Tensor, b: Tensor) -> Tensor:
    lo = torch.maximum(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2)
    hi = torch.minimum(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2)
    return (hi - lo).clamp(min=0.0)


def _iou_aligned(a: Tensor, b: Tensor, mode: str) -> Tensor:
    inter = _bev_intersection_aligned(a, b)  # [P]
    if mode == "bev":
        area_a = a[:, 3] * a[:, 4]
        area_b = b[:, 3] * b[:, 4]
    else:
        inter = inter * _z_overlap(a, b)
        area_a = a[:, 3] * a[:, 4] * a[:, 5]
        area_b = b[:, 3] * b[:, 4] * b[:, 5]
    union = area_a + area_b - inter
    return torch.where(union > 0, inter / union.clamp(min=1e-12), torch.zeros_like(union))


def bev_iou_aligned(a: Tensor, b: Tensor) -> Tensor:
    """Rotated BEV IoU of row-aligned boxes a, b: [M, 7]; returns [M] in a's dtype."""
    return _iou_aligned(a.to(torch.float64), b.to(torch.float64), "bev").to(a.dtype)


def iou_3d_aligned(a: Tensor, b: Tensor) -> Tensor:
    """3D IoU (BEV intersection x z overlap) of row-aligned boxes a, b: [M, 7]; returns [M]."""
    return _iou_aligned(a.to(torch.float64), b.to(torch.float64), "3d").to(a.dtype)


def _overlap_candidates(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """(i, j) pairs whose circumscribed BEV circles overlap. a: [M, 7], b: [K, 7] float64."""
    ra = 0.5 * torch.sqrt(a[:, 3] ** 2 + a[:, 4] ** 2)  # [M]
    rb = 0.5 * torch.sqrt(b[:, 3] ** 2 + b[:, 4] ** 2)  # [K]
    rows_i, rows_j = [], []
    step = max(1, PAIR_CHUNK // max(1, b.shape[0]))
    for first in range(0, a.shape[0], step):
        ca = a[first : first + step]
        dist = torch.cdist(ca[:, :2], b[:, :2], compute_mode="donot_use_mm_for_euclid_dist")  # [m, K]
        near = dist <= (ra[first : first + step, None] + rb[None, :]) * (1 + 1e-6) + 1e-6
        i, j = torch.nonzero(near, as_tuple=True)
        rows_i.append(i + first)
        rows_j.append(j)
    if not rows_i:
        empty = torch.zeros(0, dtype=torch.int64, device=a.device)
        return empty, empty.clone()
    return torch.cat(rows_i), torch.cat(rows_j)


def _iou_matrix(a: Tensor, b: Tensor, mode: str) -> Tensor:
    a64 = a.to(torch.float64)
    b64 = b.to(torch.float64)
    out = a64.new_zeros((a.shape[0], b.shape[0]))  # [M, K]
    if a.shape[0] == 0 or b.shape[0] == 0:
        return out.to(a.dtype)
    i, j = _overlap_candidates(a64, b64)
    if i.numel():
        out[i, j] = _iou_aligned(a64.index_select(0, i), b64.index_select(0, j), mode)
    return out.to(a.dtype)


def bev_iou(a: Tensor, b: Tensor) -> Tensor:
    """Rotated BEV IoU matrix of boxes a: [M, 7] and b: [K, 7]; returns [M, K] in a's dtype.

    Only pairs whose circumscribed circles overlap are clipped (Sutherland-Hodgman); the rest are 0.
    """
    return _iou_matrix(a, b, "bev")


def iou_3d(a: Tensor, b: Tensor) -> Tensor:
    """3D IoU matrix (BEV intersection area x z overlap / union volume); a: [M, 7], b: [K, 7] -> [M, K]."""
    return _iou_matrix(a, b, "3d")


# ---------------------------------------------------------------------------------------------------
# NMS


def _greedy_nms(boxes: Tensor, scores: Tensor, same_group: Tensor | None, iou_threshold: float, max_out):
    num = boxes.shape[0]
    device = boxes.device
    if num == 0:
        return torch.zeros(0, dtype=torch.int64, device=device)
    order = torch.sort(scores, descending=True, stable=True).indices  # [M]
    sb = boxes.index_select(0, order).to(torch.float64)  # [M, 7] in score order
    i, j = _overlap_candidates(sb, sb)
    upper = i < j
    i, j = i[upper], j[upper]
    if same_group is not None:
        g = same_group.index_select(0, order)
        same = g.index_select(0, i) == g.index_select(0, j)
        i, j = i[same], j[same]
    iou = _iou_aligned(sb.index_select(0, i), sb.index_select(0, j), "bev")
    over = iou > iou_threshold
    i_cpu = i[over].cpu().numpy()
    j_cpu = j[over].cpu().numpy()
    suppress = np.zeros((num, num), dtype=bool)  # [M, M] in score order; row suppresses column
    suppress[i_cpu, j_cpu] = True
    removed = np.zeros(num, dtype=bool)
    keep: list[int] = []
    limit = num if max_out is None else int(max_out)
    for k in range(num):
        if len(keep) >= limit:
            break
        if removed[k]:
            continue
        keep.append(k)
        removed |= suppress[k]
    kept = torch.as_tensor(keep, dtype=torch.int64).to(device)
    return order.index_select(0, kept)


def nms_bev(boxes: Tensor, scores: Tensor, iou_threshold: float, max_out: int | None = None) -> Tensor:
    """Greedy rotated-BEV non-maximum suppression.

    boxes: [M, 7]; scores: [M]; a box is suppressed by a kept, higher-scoring box when their BEV IoU
    > iou_threshold. Returns kept indices [K] int64 in descending score order (ties by index).
    Host sync: the greedy loop runs on the CPU over the sparse IoU > threshold pairs.
    """
    return _greedy_nms(boxes, scores, None, iou_threshold, max_out)


def batched_nms_bev(
    boxes: Tensor, scores: Tensor, group_ids: Tensor, iou_threshold: float, max_out: int | None = None
) -> Tensor:
    """Greedy rotated-BEV NMS where boxes of different groups (e.g. classes) never suppress each other.

    boxes: [M, 7]; scores: [M]; group_ids: [M] int64. Returns kept indices [K] in descending score order.
    """
    return _greedy_nms(boxes, scores, group_ids, iou_threshold, max_out)
