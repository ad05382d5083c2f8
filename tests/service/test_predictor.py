"""Predictor: canonical model input from sensor clouds, batching invariance, boxes back in the cloud's frame."""

from __future__ import annotations

import numpy as np
import pytest

from fsd.structures import transform_points
from service.predictor import IDENTITY, Predictor, SensorTransform, model_points


def test_model_points_picks_columns_scales_and_transforms() -> None:
    rng = np.random.default_rng(0)
    raw = rng.uniform(0, 255, size=(50, 5)).astype(np.float32)  # columns: ring, z, intensity, x, y
    fields = ("ring", "z", "intensity", "x", "y")
    t = np.eye(4)
    t[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    t[:3, 3] = [1.0, 2.0, 1.73]
    out = model_points(raw, fields, SensorTransform(t, 1 / 255))
    xyz = raw[:, [3, 4, 1]]
    expected = transform_points(np.concatenate([xyz, np.zeros((50, 1), np.float32)], 1), t)[:, :3]
    assert out.dtype == np.float32 and out.shape == (50, 4) and out.flags.writeable
    np.testing.assert_allclose(out[:, :3], expected, rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(out[:, 3], np.clip(raw[:, 2] / 255, 0, 1), rtol=1e-6)


def test_model_points_without_intensity_and_empty() -> None:
    out = model_points(np.ones((3, 3), np.float32), ("x", "y", "z"), IDENTITY)
    assert np.array_equal(out, [[1, 1, 1, 0]] * 3)
    assert model_points(np.zeros((0, 4), np.float32), ("x", "y", "z", "intensity"), IDENTITY).shape == (0, 4)


@pytest.fixture(scope="module")
def predictor(checkpoint) -> Predictor:
    """The capped 'cpu' config (conftest.small_cfg) through fsd.load_detector(path), as the worker loads it."""
    import fsd

    return Predictor(fsd.load_detector(str(checkpoint)))


def test_shipped_preset_loads_and_warms_up() -> None:
    import fsd

    p = Predictor(fsd.load_detector("cpu"))
    assert p.warm_up(2000) > 0
    assert p.class_names == ("car", "truck", "bus", "pedestrian", "cyclist")


def test_batch_of_four_equals_four_singles(predictor: Predictor, clouds: list[np.ndarray]) -> None:
    four = [c[::3] for c in clouds[:4]]  # ~1700 points each: fast on a shared CPU
    batched = predictor.predict(four, [IDENTITY] * 4)
    singles = [predictor.predict([c], [IDENTITY])[0] for c in four]
    assert sum(len(d) for d in batched) > 0, "the capped config must produce boxes"
    for a, b in zip(batched, singles, strict=True):
        np.testing.assert_allclose(a.boxes, b.boxes, rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(a.scores, b.scores, rtol=1e-5, atol=1e-5)
        assert np.array_equal(a.labels, b.labels)


def test_boxes_come_back_in_the_sensor_frame(predictor: Predictor, clouds: list[np.ndarray]) -> None:
    canonical = np.ascontiguousarray(clouds[0][::3])
    # An extrinsic of exact 0 / +-1 entries: sensor -> canonical -> sensor is exact in float32.
    t = np.array([[0.0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    sensor_pts = transform_points(canonical, np.linalg.inv(t))
    tf = SensorTransform(t, 1.0)
    prepared = model_points(sensor_pts, ("x", "y", "z", "intensity"), tf)
    assert np.array_equal(prepared, canonical)
    (det,) = predictor.predict([prepared], [tf])
    (ref,) = predictor.predict([canonical], [IDENTITY])
    assert len(det) == len(ref) > 0
    np.testing.assert_allclose(det.boxes, ref.transformed(np.linalg.inv(t)).boxes, atol=1e-4)
