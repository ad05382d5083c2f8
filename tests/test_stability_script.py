"""benchmarks/stability.py's rigid motions: the cloud moves, the boxes move back onto the originals."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from fsd.structures import Detections, transform_points


@pytest.fixture(scope="module")
def stability():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "stability.py"
    spec = importlib.util.spec_from_file_location("stability", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_rigid_is_a_turn_then_a_move(stability):
    m = stability.rigid(shift_x=0.2, yaw_deg=90.0)
    np.testing.assert_allclose(m @ [1.0, 0.0, 0.0, 1.0], [0.2, 1.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-12)


def test_moved_cloud_and_boxes_moved_back(stability):
    rng = np.random.default_rng(0)
    points = np.c_[rng.uniform(-40, 40, (50, 3)), rng.uniform(0, 1, (50, 1))].astype(np.float32)
    m = stability.rigid(shift_x=0.2, yaw_deg=0.5)
    out = transform_points(points, m)
    np.testing.assert_array_equal(out[:, 3], points[:, 3])  # intensity untouched
    np.testing.assert_allclose(out[:, :3], points[:, :3] @ m[:3, :3].T + m[:3, 3], atol=1e-4)
    assert np.abs(out[:, :3] - points[:, :3]).max() > 0.2  # it did move them
    boxes = np.c_[points[:5, :3], np.full((5, 3), 2.0), rng.uniform(-3, 3, 5)].astype(np.float32)
    dets = Detections(boxes, np.ones(5, np.float32), np.zeros(5, np.int64))
    back = dets.transformed(m).transformed(np.linalg.inv(m))
    a, n = stability.kept_boxes(dets, back, 0.3)
    assert (a, n) == (5, 5)
    far = dets.transformed(stability.rigid(shift_x=0.3))
    assert stability.kept_boxes(dets, far, 0.3) == (0, 5)
