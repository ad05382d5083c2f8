"""Box geometry against shapely polygons and dense / Python-loop oracles."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from shapely.geometry import Polygon

from fsd.data.real_data import real_data_root
from fsd.ops import boxes as box_ops
from fsd.ops.boxes import (
    batched_nms_bev,
    bev_iou,
    bev_iou_aligned,
    box_corners_3d,
    box_corners_bev,
    iou_3d,
    iou_3d_aligned,
    nms_bev,
    points_in_boxes,
    points_in_boxes_mask,
    points_in_boxes_pairs,
    spread_order,
)


def _poly(box) -> Polygon:
    x, y, _, length, width, _, yaw = [float(v) for v in box]
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = length / 2, width / 2
    pts = [
        (x + dx * c - dy * s, y + dx * s + dy * c) for dx, dy in [(hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)]
    ]
    return Polygon(pts)


def _shapely_iou(a, b, mode: str) -> float:
    pa, pb = _poly(a), _poly(b)
    inter = pa.intersection(pb).area
    if mode == "bev":
        union = pa.area + pb.area - inter
    else:
        zo = max(0.0, min(a[2] + a[5] / 2, b[2] + b[5] / 2) - max(a[2] - a[5] / 2, b[2] - b[5] / 2))
        inter *= zo
        union = a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - inter
    return inter / union if union > 0 else 0.0


def _random_boxes(n: int, seed: int, spread: float = 4.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xyz = torch.rand(n, 3, generator=g, dtype=torch.float64) * spread - spread / 2
    dims = torch.rand(n, 3, generator=g, dtype=torch.float64) * 4 + 0.3
    yaw = torch.rand(n, 1, generator=g, dtype=torch.float64) * 2 * math.pi - math.pi
    return torch.cat([xyz, dims, yaw], dim=1)


def test_corners():
    box = torch.tensor([[1.0, 2.0, 3.0, 4.0, 2.0, 1.0, math.pi / 2]], dtype=torch.float64)
    bev = box_corners_bev(box)[0]
    torch.testing.assert_close(
        bev, torch.tensor([[0.0, 4.0], [0.0, 0.0], [2.0, 0.0], [2.0, 4.0]], dtype=torch.float64)
    )
    assert Polygon(bev.tolist()).exterior.is_ccw
    c3 = box_corners_3d(box)[0]
    assert c3.shape == (8, 3)
    assert c3[:4, 2].tolist() == [2.5] * 4 and c3[4:, 2].tolist() == [3.5] * 4
    assert box_corners_3d(torch.zeros(0, 7)).shape == (0, 8, 3)


def test_bev_and_3d_iou_match_shapely_random():
    a = _random_boxes(40, 1)
    b = _random_boxes(30, 2)
    got_bev = bev_iou(a, b)
    got_3d = iou_3d(a, b)
    exp_bev = torch.tensor(
        [[_shapely_iou(x.tolist(), y.tolist(), "bev") for y in b] for x in a], dtype=torch.float64
    )
    exp_3d = torch.tensor(
        [[_shapely_iou(x.tolist(), y.tolist(), "3d") for y in b] for x in a], dtype=torch.float64
    )
    assert (exp_bev > 0).sum() > 100  # the test exercises real overlaps
    torch.testing.assert_close(got_bev, exp_bev, atol=1e-5, rtol=0)
    torch.testing.assert_close(got_3d, exp_3d, atol=1e-5, rtol=0)
    torch.testing.assert_close(bev_iou_aligned(a[:30], b), exp_bev.diagonal(), atol=1e-5, rtol=0)
    torch.testing.assert_close(iou_3d_aligned(a[:30], b), exp_3d.diagonal(), atol=1e-5, rtol=0)


def test_iou_special_cases():
    base = [0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.3]
    cases = torch.tensor(
        [
            base,  # identical
            [4.0 * math.cos(0.3), 4.0 * math.sin(0.3), 0.0, 4.0, 2.0, 1.5, 0.3],  # touching edge
            [20.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.3],  # disjoint
            [0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.3 + math.pi / 4],  # rotated 45 deg
            [0.5, 0.2, 0.6, 3.0, 3.0, 1.0, -1.0],  # partial in z as well
            [0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.3 + math.pi],  # flipped heading: same footprint
        ],
        dtype=torch.float64,
    )
    a = torch.tensor([base], dtype=torch.float64).expand(len(cases), -1)
    exp = torch.tensor([_shapely_iou(base, c.tolist(), "bev") for c in cases], dtype=torch.float64)
    torch.testing.assert_close(bev_iou_aligned(a, cases), exp, atol=1e-5, rtol=0)
    exp3 = torch.tensor([_shapely_iou(base, c.tolist(), "3d") for c in cases], dtype=torch.float64)
    torch.testing.assert_close(iou_3d_aligned(a, cases), exp3, atol=1e-5, rtol=0)
    assert abs(float(bev_iou_aligned(a, cases)[0]) - 1.0) < 1e-9
    assert float(bev_iou(cases[:1], cases[2:3])) == 0.0
    assert bev_iou(torch.zeros(0, 7), cases).shape == (0, 6)
    assert iou_3d(cases, torch.zeros(0, 7)).shape == (6, 0)
    assert bev_iou_aligned(torch.zeros(0, 7), torch.zeros(0, 7)).shape == (0,)
    assert bev_iou(cases.float(), cases.float()).dtype == torch.float32


def test_points_in_boxes_inclusive_mask():
    boxes = torch.tensor([[0.0, 0.0, 0.0, 2.0, 1.0, 1.0, 0.0], [0.0, 0.0, 0.0, 2.0, 1.0, 1.0, math.pi / 2]])
    pts = torch.tensor(
        [[1.0, 0.5, 0.5], [1.0001, 0.0, 0.0], [0.0, 0.9, 0.0], [0.0, 0.0, -0.5], [5.0, 5.0, 5.0]]
    )
    mask = points_in_boxes_mask(pts, boxes)
    assert mask.tolist() == [[True, False], [False, False], [False, True], [True, True], [False, False]]
    assert points_in_boxes(pts, boxes).tolist() == [0, -1, 1, 0, -1]


def _dense_pairs(points, pb, boxes, bb):
    mask = points_in_boxes_mask(points, boxes) & (pb[:, None] == bb[None, :])
    p, b = mask.nonzero(as_tuple=True)
    order = torch.argsort(b * len(points) + p)
    return p[order], b[order]


@pytest.mark.parametrize("chunk", [None, 50])
def test_pairs_match_dense_mask(monkeypatch, chunk):
    if chunk is not None:
        monkeypatch.setattr(box_ops, "PAIR_CHUNK", chunk)
    g = torch.Generator().manual_seed(7)
    points = torch.rand(6000, 3, generator=g) * torch.tensor([40.0, 30.0, 4.0]) - torch.tensor(
        [20.0, 15.0, 1.0]
    )
    pb = torch.randint(0, 2, (6000,), generator=g)
    boxes = _random_boxes(60, 8, spread=30.0).float()
    boxes[:, 2] = 0.5
    boxes[:, 5] += 1.0
    boxes[:5, 3:5] *= 4  # a few large boxes
    boxes[5, :2] = torch.tensor([100.0, 100.0])  # far outside every point
    bb = torch.randint(0, 2, (60,), generator=g)
    p, b = points_in_boxes_pairs(points, pb, boxes, bb)
    ep, eb = _dense_pairs(points, pb, boxes, bb)
    assert len(ep) > 1000
    assert torch.equal(p, ep) and torch.equal(b, eb)
    p3, b3 = points_in_boxes_pairs(points, pb, boxes, bb, max_points_per_box=3)
    first = torch.tensor([int((pb == b).nonzero()[0]) for b in range(2)])
    key = spread_order(ep - first[pb[ep]])
    keep = [i for i in range(len(eb)) if int(((eb == eb[i]) & (key < key[i])).sum()) < 3]
    assert torch.equal(p3, ep[keep]) and torch.equal(b3, eb[keep])
    assert int(torch.bincount(b3).max()) == 3
    assert torch.equal(points_in_boxes(points, boxes), _first_box(points_in_boxes_mask(points, boxes)))


def _first_box(mask):
    out = torch.full((mask.shape[0],), -1, dtype=torch.int64)
    for i in range(mask.shape[0]):
        hits = mask[i].nonzero()
        if len(hits):
            out[i] = hits[0, 0]
    return out


def test_pairs_empty_and_single():
    one = torch.zeros(1, dtype=torch.int64)
    p, b = points_in_boxes_pairs(torch.zeros(0, 3), torch.zeros(0, dtype=torch.int64), torch.zeros(1, 7), one)
    assert p.shape == (0,) and b.shape == (0,)
    box = torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    p, b = points_in_boxes_pairs(torch.zeros(1, 3), one, box, one)
    assert p.tolist() == [0] and b.tolist() == [0]
    p, b = points_in_boxes_pairs(torch.zeros(1, 3), one, box, one + 1)  # other sample
    assert p.numel() == 0
    assert points_in_boxes(torch.zeros(2, 3), torch.zeros(0, 7)).tolist() == [-1, -1]


def _greedy_oracle(boxes, scores, groups, thr):
    order = sorted(range(len(boxes)), key=lambda i: (-float(scores[i]), i))
    keep = []
    for i in order:
        if all(
            groups[i] != groups[k] or _shapely_iou(boxes[i].tolist(), boxes[k].tolist(), "bev") <= thr
            for k in keep
        ):
            keep.append(i)
    return keep


@pytest.mark.parametrize("thr", [0.1, 0.5])
def test_nms_matches_greedy_oracle(thr):
    boxes = _random_boxes(120, 11, spread=12.0)
    scores = torch.rand(120, generator=torch.Generator().manual_seed(12), dtype=torch.float64)
    groups = torch.randint(0, 3, (120,), generator=torch.Generator().manual_seed(13))
    zero = [0] * 120
    assert nms_bev(boxes, scores, thr).tolist() == _greedy_oracle(boxes, scores, zero, thr)
    assert batched_nms_bev(boxes, scores, groups, thr).tolist() == _greedy_oracle(
        boxes, scores, groups.tolist(), thr
    )
    assert nms_bev(boxes, scores, thr, max_out=5).tolist() == _greedy_oracle(boxes, scores, zero, thr)[:5]


def test_nms_empty_and_duplicates():
    assert nms_bev(torch.zeros(0, 7), torch.zeros(0), 0.5).shape == (0,)
    box = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    boxes = box.repeat(3, 1)
    assert nms_bev(boxes, torch.tensor([0.2, 0.9, 0.5]), 0.5).tolist() == [1]
    assert batched_nms_bev(boxes, torch.tensor([0.2, 0.9, 0.5]), torch.tensor([0, 0, 1]), 0.5).tolist() == [
        1,
        2,
    ]
    assert nms_bev(box, torch.ones(1), 0.5).tolist() == [0]


def test_large_pairs_do_not_need_dense_memory():
    g = torch.Generator().manual_seed(0)
    points = torch.rand(200_000, 3, generator=g) * torch.tensor([200.0, 200.0, 6.0]) - torch.tensor(
        [100.0, 100.0, 1.0]
    )
    boxes = _random_boxes(1000, 3, spread=180.0).float()
    boxes[:, 2] = 1.0
    p, b = points_in_boxes_pairs(
        points, torch.zeros(200_000, dtype=torch.int64), boxes, torch.zeros(1000, dtype=torch.int64)
    )
    sample = torch.arange(0, 1000, 97)
    mask = points_in_boxes_mask(points, boxes[sample])
    for k, m in enumerate(sample.tolist()):
        assert torch.equal(p[b == m], mask[:, k].nonzero().flatten())
    assert np.all(np.diff(b.numpy()) >= 0)


def test_av2_stored_point_counts_are_reproduced():
    """Counting with points_in_boxes_pairs gives AV2's num_interior_pts for every box of the real fixture."""
    feather = pytest.importorskip("pyarrow.feather")
    root = real_data_root() / "av2" / "sensor" / "val"  # $FSD_REAL_DATA, which tests/conftest.py defaults
    logs = sorted(root.glob("*")) if root.is_dir() else []
    if not logs:
        pytest.skip("AV2 fixture not present")
    ann = feather.read_table(logs[0] / "annotations.feather").to_pydict()
    checked = 0
    for lidar in sorted((logs[0] / "sensors" / "lidar").glob("*.feather")):
        sweep = feather.read_table(lidar)
        xyz = torch.from_numpy(np.stack([sweep.column(c).to_numpy().astype(np.float32) for c in "xyz"], 1))
        ts = int(lidar.stem)
        rows = [i for i, t in enumerate(ann["timestamp_ns"]) if t == ts]
        boxes = torch.tensor(
            [
                [ann["tx_m"][i], ann["ty_m"][i], ann["tz_m"][i], ann["length_m"][i], ann["width_m"][i]]
                + [ann["height_m"][i], 2 * math.atan2(ann["qz"][i], ann["qw"][i])]
                for i in rows
            ],
            dtype=torch.float64,
        )
        stored = torch.tensor([ann["num_interior_pts"][i] for i in rows])
        zeros_p = torch.zeros(len(xyz), dtype=torch.int64)
        _, box_idx = points_in_boxes_pairs(xyz, zeros_p, boxes, torch.zeros(len(boxes), dtype=torch.int64))
        assert torch.equal(torch.bincount(box_idx, minlength=len(boxes)), stored)
        checked += len(rows)
    assert checked > 100


def test_pairs_boxes_in_fewer_samples_than_points():
    g = torch.Generator().manual_seed(7)
    points = torch.rand(4000, 3, generator=g) * torch.tensor([60.0, 60.0, 3.0]) - torch.tensor(
        [30.0, 30.0, 0.0]
    )
    pb = torch.randint(0, 3, (4000,), generator=g)
    boxes = _random_boxes(12, 9, spread=25.0).float()
    boxes[:, 2] = 1.0
    boxes[:, 5] += 1.0
    bb = torch.zeros(12, dtype=torch.int64)  # every box in sample 0, points in samples 0-2
    p, b = points_in_boxes_pairs(points, pb, boxes, bb)
    ep, eb = _dense_pairs(points, pb, boxes, bb)
    assert len(ep) > 20
    assert torch.equal(p, ep) and torch.equal(b, eb)


def test_pairs_find_points_on_rotated_edges_and_corners():
    """The per-slab y-ranges hug each rotated rectangle; points on its edges and corners (inclusive test)
    and just outside are classified as the dense mask does."""
    g = torch.Generator().manual_seed(11)
    boxes = _random_boxes(40, 6, spread=20.0).double()
    boxes[:, 6] = torch.rand(40, generator=g, dtype=torch.float64) * 2 * math.pi
    corners = box_corners_bev(boxes)  # [M, 4, 2]
    t = torch.rand(40, 4, 6, 1, generator=g, dtype=torch.float64)
    edge = corners[:, :, None] + t * (corners.roll(-1, dims=1) - corners)[:, :, None]  # [M, 4, 6, 2]
    xy = torch.cat([corners.reshape(-1, 2), edge.reshape(-1, 2)])  # [M * 4 + M * 24, 2]
    owner = torch.cat([torch.arange(40).repeat_interleave(4), torch.arange(40).repeat_interleave(24)])
    centre = boxes[owner, :2]
    xy = torch.cat([xy, centre + (xy - centre) * 1.0001, centre + (xy - centre) * 0.9999])  # on, out, in
    z = boxes[owner.repeat(3), 2:3]
    points = torch.cat([xy, z], 1)
    pb = torch.zeros(len(points), dtype=torch.int64)
    bb = torch.zeros(len(boxes), dtype=torch.int64)
    p, b = points_in_boxes_pairs(points, pb, boxes, bb)
    ep, eb = _dense_pairs(points, pb, boxes, bb)
    assert len(ep) >= 40 * 28  # every inner copy at least
    assert torch.equal(p, ep) and torch.equal(b, eb)


@pytest.mark.parametrize("cap", [1, 7, 40, 400])
def test_capped_pairs_are_each_box_smallest_hashes(cap):
    """The per-box hash bound that prunes pairs before ranking keeps exactly the cap smallest hashes of every
    box, also for boxes with fewer survivors than cap (they keep all their pairs) and boxes under the cap."""
    g = torch.Generator().manual_seed(3)
    points = torch.rand(20000, 3, generator=g) * torch.tensor([20.0, 20.0, 2.0]) - torch.tensor(
        [10.0, 10.0, 0.0]
    )
    boxes = _random_boxes(30, 2, spread=16.0).float()
    boxes[:, 2], boxes[:, 5] = 1.0, 2.0
    boxes[:4, 3:5] *= 3  # dense boxes: thousands of points
    pb = torch.zeros(20000, dtype=torch.int64)
    bb = torch.zeros(30, dtype=torch.int64)
    ep, eb = _dense_pairs(points, pb, boxes, bb)
    assert int(torch.bincount(eb).max()) > 10 * cap or cap == 400
    wp, wb = _capped_oracle(ep, eb, cap)
    p, b = points_in_boxes_pairs(points, pb, boxes, bb, max_points_per_box=cap)
    assert torch.equal(p, wp) and torch.equal(b, wb)


def _capped_oracle(ep, eb, cap, pb=None):
    """Each box's cap pairs of smallest hash of the point's index within its sample (pb: the points' samples)."""
    local = ep
    if pb is not None:
        first = torch.tensor([int((pb == s).nonzero()[0]) for s in range(int(pb.max()) + 1)])
        local = ep - first[pb[ep]]
    key = spread_order(local)
    want = torch.zeros(len(ep), dtype=torch.bool)
    for b in torch.unique(eb):
        rows = (eb == b).nonzero().flatten()
        want[rows[torch.argsort(key[rows])[:cap]]] = True
    return ep[want], eb[want]


@pytest.mark.parametrize("cap", [2, 16, 60])
def test_capped_pairs_retest_boxes_the_hash_prefilter_left_short(monkeypatch, cap):
    """Tall clutter above low boxes: most candidates fail the z test, so the hash prefilter leaves boxes with
    fewer than cap inside points; those are tested again in full and the result is still each box's cap
    smallest hashes."""
    monkeypatch.setattr(box_ops, "CAP_PREFILTER", 1)
    passes = []
    real = box_ops.expand_ranges

    def counting(start, count, chunk):
        passes.append(int(count.sum()))
        yield from real(start, count, chunk)

    monkeypatch.setattr(box_ops, "expand_ranges", counting)
    g = torch.Generator().manual_seed(5)
    points = torch.rand(30000, 3, generator=g) * torch.tensor([20.0, 20.0, 30.0]) - torch.tensor(
        [10.0, 10.0, 0.0]
    )
    boxes = _random_boxes(25, 4, spread=16.0).float()
    boxes[:, 2], boxes[:, 5] = 1.0, 2.0  # z in [0, 2]: about 7% of the candidates are inside
    boxes[:3, 3:5] *= 3
    pb = torch.zeros(30000, dtype=torch.int64)
    bb = torch.zeros(25, dtype=torch.int64)
    ep, eb = _dense_pairs(points, pb, boxes, bb)
    wp, wb = _capped_oracle(ep, eb, cap)
    p, b = points_in_boxes_pairs(points, pb, boxes, bb, max_points_per_box=cap)
    assert len(passes) == 2  # the second pass re-tested the short boxes
    assert torch.equal(p, wp) and torch.equal(b, wb)


def test_pairs_fall_back_to_int64_keys(monkeypatch):
    """Keys that do not fit int32 (many samples, fine y quanta) use int64; the pairs are the dense mask's."""
    monkeypatch.setattr(box_ops, "Y_QUANTA_PER_CELL", 1 << 22)
    g = torch.Generator().manual_seed(9)
    points = torch.rand(3000, 3, generator=g) * torch.tensor([30.0, 30.0, 3.0]) - torch.tensor(
        [15.0, 15.0, 0.0]
    )
    pb = torch.randint(0, 3, (3000,), generator=g)
    boxes = _random_boxes(30, 6, spread=25.0).float()
    boxes[:, 2], boxes[:, 5] = 1.0, 2.0
    bb = torch.randint(0, 3, (30,), generator=g)
    p, b = points_in_boxes_pairs(points, pb, boxes, bb)
    ep, eb = _dense_pairs(points, pb, boxes, bb)
    assert len(ep) > 50
    assert torch.equal(p, ep) and torch.equal(b, eb)
    p7, b7 = points_in_boxes_pairs(points, pb, boxes, bb, max_points_per_box=7)
    wp, wb = _capped_oracle(ep, eb, 7, pb)
    assert torch.equal(p7, wp) and torch.equal(b7, wb)


# ---------------------------------------------------------------------------------------------------
# points_in_boxes_pairs, phase by phase


def _phase_scene(seed: int = 0, n: int = 4000, m: int = 12):
    g = torch.Generator().manual_seed(seed)
    pts = (torch.rand(n, 4, generator=g) * 2 - 1) * torch.tensor([40.0, 40.0, 3.0, 1.0])
    pb = torch.randint(0, 2, (n,), generator=g).sort().values
    centre = (torch.rand(m, 3, generator=g) * 2 - 1) * torch.tensor([35.0, 35.0, 1.0])
    size = torch.rand(m, 3, generator=g) * torch.tensor([8.0, 4.0, 3.0]) + 1.0
    yaw = torch.rand(m, 1, generator=g) * 6.3 - 3.15
    boxes = torch.cat([centre, size, yaw], 1)
    bb = torch.randint(0, 2, (m,), generator=g)
    inside = points_in_boxes_mask(pts, boxes) & (pb[:, None] == bb[None, :])  # [N, M] the brute-force truth
    return pts, pb, boxes, bb, inside


def test_pairs_phase_1_near_points_hold_every_inside_point() -> None:
    pts, pb, boxes, bb, inside = _phase_scene()
    near = set(box_ops._near_points(box_ops._pair_grid(pts, pb, boxes, bb)).tolist())
    assert set(torch.nonzero(inside.any(1)).flatten().tolist()) <= near
    assert len(near) < pts.shape[0]  # the occupancy grid skips points far from every box


def test_pairs_phase_2_queries_cover_every_inside_pair() -> None:
    pts, pb, boxes, bb, inside = _phase_scene(1)
    grid = box_ops._pair_grid(pts, pb, boxes, bb)
    s = box_ops._sort_points(grid, box_ops._near_points(grid))
    assert bool((s.sorted_key[1:] >= s.sorted_key[:-1]).all())
    q_box, start, count = box_ops._box_queries(grid, s)
    candidates = {
        (int(s.order[p]), int(b))
        for b, st, c in zip(q_box, start, count, strict=True)
        for p in range(st, st + c)
    }
    truth = {(int(p), int(b)) for p, b in torch.nonzero(inside).tolist()}
    assert truth <= candidates  # a superset: the exact test decides
    c = box_ops._candidates(grid, s, capped=False)
    p, b, h = box_ops._inside_pairs(c, c.count, None)
    assert h is None and set(zip(p.tolist(), b.tolist(), strict=True)) == truth


@pytest.mark.parametrize("cap", [1, 7, 40])
def test_pairs_phase_3_capped_selection_keeps_the_smallest_hashes(cap: int) -> None:
    pts, pb, boxes, bb, inside = _phase_scene(2, n=20_000)
    grid = box_ops._pair_grid(pts, pb, boxes, bb)
    c = box_ops._candidates(grid, box_ops._sort_points(grid, box_ops._near_points(grid)), capped=True)
    p, b = box_ops._capped_pairs(c, cap)
    first = torch.searchsorted(pb, pb, side="left")  # index of each point within its own sample
    for box in range(boxes.shape[0]):
        members = torch.nonzero(inside[:, box]).flatten()
        want = members[torch.argsort(box_ops.spread_order(members - first[members]))][:cap]
        assert sorted(p[b == box].tolist()) == sorted(want.tolist())
