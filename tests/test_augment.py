"""Training augmentation: membership of points in boxes survives each transform; flips; GT sampling."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from shapely.geometry import Polygon

from fsd.data.augment import (
    AugmentConfig,
    GTDatabase,
    augment,
    flip_x,
    flip_y,
    global_rot_scale_trans,
    gt_sample,
    random_flip,
)
from fsd.sim import SimConfig, simulate_frame
from fsd.structures import CLASS_NAMES, Frame

CFG = replace(
    SimConfig.training(), scene_range_m=35.0, max_range_m=45.0, sensor="vlp32", azimuth_steps=(800, 800)
)


def counts_oracle(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Points inside each box [M], inclusive, one box at a time in plain numpy."""
    out = []
    for x, y, z, ln, w, h, yaw in np.asarray(boxes, dtype=np.float64):
        d = points[:, :3].astype(np.float64) - [x, y, z]
        lx = d[:, 0] * np.cos(yaw) + d[:, 1] * np.sin(yaw)
        ly = -d[:, 0] * np.sin(yaw) + d[:, 1] * np.cos(yaw)
        out.append(int(((np.abs(lx) <= ln / 2) & (np.abs(ly) <= w / 2) & (np.abs(d[:, 2]) <= h / 2)).sum()))
    return np.array(out, dtype=np.int64)


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    return [simulate_frame(s, CFG) for s in range(4)]


def _bev_polys(boxes: np.ndarray) -> list[Polygon]:
    polys = []
    for x, y, _, ln, w, _, yaw in boxes.astype(np.float64):
        c, s = np.cos(yaw), np.sin(yaw)
        half = ((ln / 2, w / 2), (-ln / 2, w / 2), (-ln / 2, -w / 2), (ln / 2, -w / 2))
        polys.append(Polygon([(x + c * a - s * b, y + s * a + c * b) for a, b in half]))
    return polys


def _assert_wrapped(yaw: np.ndarray) -> None:
    assert np.all(yaw >= -np.pi) and np.all(yaw < np.pi)


@pytest.mark.parametrize("transform", ["flip_x", "flip_y", "random_flip", "rot_scale_trans"])
def test_points_in_boxes_unchanged(frames, transform):
    rng = np.random.default_rng(0)
    for f in frames:
        before = counts_oracle(f.points, f.boxes)
        np.testing.assert_array_equal(before, f.num_points)
        for _ in range(3):
            if transform == "flip_x":
                g = flip_x(f)
            elif transform == "flip_y":
                g = flip_y(f)
            elif transform == "random_flip":
                g = random_flip(f, rng)
            else:
                g = global_rot_scale_trans(f, rng)
            np.testing.assert_array_equal(counts_oracle(g.points, g.boxes), before)
            np.testing.assert_array_equal(g.num_points, before)
            _assert_wrapped(g.boxes[:, 6])
            assert g.points.dtype == np.float32 and g.boxes.dtype == np.float32
            assert len(g.points) == len(f.points)


def test_flip_yaw_conventions():
    """A box heading +x-and-left mirrors to heading +x-and-right (flip_x) or -x-and-left (flip_y)."""
    box = np.array([[3.0, 2.0, 0.8, 4.0, 2.0, 1.6, 0.3]], np.float32)
    f = Frame(np.zeros((0, 4), np.float32), box, np.zeros(1, np.int64))
    gx, gy = flip_x(f).boxes[0], flip_y(f).boxes[0]
    assert gx[1] == -2.0 and gx[6] == pytest.approx(-0.3)
    assert gy[0] == -3.0 and gy[6] == pytest.approx(np.pi - 0.3)
    edge = Frame(
        np.zeros((0, 4), np.float32),
        np.array([[0, 0, 0, 1, 1, 1, -np.pi]], np.float32),
        np.zeros(1, np.int64),
    )
    _assert_wrapped(flip_x(edge).boxes[:, 6])
    _assert_wrapped(flip_y(edge).boxes[:, 6])


def test_flip_twice_is_identity(frames):
    f = frames[0]
    for flip in (flip_x, flip_y):
        g = flip(flip(f))
        np.testing.assert_array_equal(g.points, f.points)
        np.testing.assert_allclose(g.boxes[:, :6], f.boxes[:, :6], atol=0)
        np.testing.assert_allclose(np.cos(g.boxes[:, 6]), np.cos(f.boxes[:, 6]), atol=1e-6)
        np.testing.assert_allclose(np.sin(g.boxes[:, 6]), np.sin(f.boxes[:, 6]), atol=1e-6)


def test_rotation_by_known_angle_moves_points_and_yaw():
    pts = np.array([[1.0, 0.0, 0.5, 0.2]], np.float32)
    box = np.array([[1.0, 0.0, 0.5, 1.0, 1.0, 1.0, 3.0]], np.float32)
    f = Frame(pts, box, np.zeros(1, np.int64), num_points=np.ones(1, np.int64))

    class Fixed:  # a generator stand-in returning fixed draws: rotation pi/2, scale 2, no translation
        def uniform(self, lo, hi):
            return np.pi / 2 if (lo, hi) == (-np.pi / 4, np.pi / 4) else 2.0

        def normal(self, loc, scale, size):
            return np.zeros(size)

    g = global_rot_scale_trans(f, Fixed())  # type: ignore[arg-type]
    np.testing.assert_allclose(g.points[0, :3], [0.0, 2.0, 1.0], atol=1e-6)
    assert g.points[0, 3] == pytest.approx(0.2)
    np.testing.assert_allclose(g.boxes[0, :6], [0.0, 2.0, 1.0, 2.0, 2.0, 2.0], atol=1e-6)
    assert g.boxes[0, 6] == pytest.approx(3.0 + np.pi / 2 - 2 * np.pi, abs=1e-6)


def test_gt_database_and_sampling(frames):
    db = GTDatabase.build(frames[1:], min_points=5)
    assert len(db) > 10
    assert np.all(np.diff(db.offsets) >= 5)
    counts = {"car": 2, "truck": 1, "bus": 1, "pedestrian": 2, "cyclist": 2}
    target = frames[0]
    pasted_any = False
    for seed in range(5):
        g = gt_sample(target, db, np.random.default_rng(seed), counts)
        m = len(target.boxes)
        assert np.array_equal(g.boxes[:m], target.boxes)
        new = g.labels[m:]
        for name, n in counts.items():
            assert (new == CLASS_NAMES.index(name)).sum() <= n
        pasted_any |= len(new) > 0
        # No two boxes overlap in BEV (shapely oracle), pasted ones included.
        polys = _bev_polys(g.boxes)
        for i in range(m, len(polys)):
            for j in range(len(polys)):
                if i != j:
                    assert polys[i].intersection(polys[j]).area < 1e-9
        # Pasted boxes hold exactly their database points; num_points is a true recount.
        np.testing.assert_array_equal(g.num_points, counts_oracle(g.points, g.boxes))
        assert np.all(g.num_points[m:] >= 5)
        _assert_wrapped(g.boxes[:, 6])
    assert pasted_any


def test_gt_sample_empty_inputs(frames):
    empty_db = GTDatabase.build([], min_points=5)
    assert len(empty_db) == 0 and empty_db.points.shape == (0, 4)
    f = frames[0]
    assert gt_sample(f, empty_db, np.random.default_rng(0), {"car": 2}) is f
    db = GTDatabase.build(frames[1:2])
    assert gt_sample(f, db, np.random.default_rng(0), {}) is f
    empty_frame = Frame(np.zeros((0, 4), np.float32), np.zeros((0, 7), np.float32), np.zeros(0, np.int64))
    g = gt_sample(empty_frame, db, np.random.default_rng(0), {"car": 1})
    assert len(g.boxes) == 1 and g.num_points[0] == len(g.points)


def test_augment_is_deterministic_and_keeps_counts(frames):
    db = GTDatabase.build(frames[1:])
    a = augment(frames[0], np.random.default_rng(5), AugmentConfig(), db)
    b = augment(frames[0], np.random.default_rng(5), AugmentConfig(), db)
    assert a.points.tobytes() == b.points.tobytes() and a.boxes.tobytes() == b.boxes.tobytes()
    np.testing.assert_array_equal(a.num_points, counts_oracle(a.points, a.boxes))
    _assert_wrapped(a.boxes[:, 6])
    off = augment(frames[0], np.random.default_rng(5), AugmentConfig.disabled(), db)
    np.testing.assert_array_equal(off.points, frames[0].points)
    np.testing.assert_array_equal(off.boxes, frames[0].boxes)


def test_tilt_rolls_and_pitches_the_cloud_and_recounts(frames):
    from fsd.data.augment import random_tilt, tilt

    f = frames[0]
    t = tilt(f, np.radians(1.0), np.radians(-0.5))
    # a rotation: lengths from the origin are kept, points 40 m out along x move by about 0.35 m in height
    np.testing.assert_allclose(
        np.linalg.norm(t.points[:, :3], axis=1), np.linalg.norm(f.points[:, :3], axis=1), rtol=1e-5, atol=1e-4
    )
    far = np.abs(f.points[:, 0]) > 30
    dz = t.points[far, 2] - f.points[far, 2]
    np.testing.assert_allclose(
        dz, f.points[far, 0] * np.sin(np.radians(0.5)) + f.points[far, 1] * np.sin(np.radians(1.0)), atol=0.02
    )
    assert np.array_equal(t.boxes[:, 3:], f.boxes[:, 3:])  # size and yaw kept
    assert np.array_equal(t.num_points, counts_oracle(t.points, t.boxes))  # recounted
    assert np.array_equal(t.labels, f.labels) and np.array_equal(t.points[:, 3:], f.points[:, 3:])
    # augment() applies it only when tilt_std > 0, deterministically per generator
    off = augment(f, np.random.default_rng(3), AugmentConfig.disabled())
    assert np.array_equal(off.points, f.points)
    cfg = replace(AugmentConfig.disabled(), tilt_std=np.radians(1.0))
    on = augment(f, np.random.default_rng(3), cfg)
    assert not np.array_equal(on.points, f.points)
    assert np.array_equal(on.points, augment(f, np.random.default_rng(3), cfg).points)
    assert np.array_equal(on.num_points, counts_oracle(on.points, on.boxes))
    assert not np.array_equal(random_tilt(f, np.random.default_rng(4), np.radians(1.0)).points, on.points)
