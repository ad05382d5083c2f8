"""Sample-parallel batches (Detector lanes): concurrent sub-batches give each cloud its detections alone."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch
from fsd_helpers import TINY, permissive

from fsd.detector import Detector
from fsd.model.fsd import FSD


@pytest.fixture
def two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def _detector(lanes):
    torch.manual_seed(1)
    return Detector(FSD(permissive(TINY)), "tiny", "cpu", "random-init", lanes=lanes)


def test_lanes_give_each_cloud_its_batch_detections(small_frames, two_threads):
    clouds = [f.points for f in small_frames[:3]]
    lanes, plain = _detector(None), _detector(1)
    assert lanes.lanes_for(3) == 2 and plain.lanes_for(3) == 1 and lanes.lanes_for(1) == 1
    seen = set()
    real = lanes._predict_batch

    def spy(part):
        seen.add(threading.current_thread().name)
        return real(part)

    lanes._predict_batch = spy  # type: ignore[method-assign]
    got = lanes.predict(clouds)
    want = plain.predict(clouds)
    assert len(seen) == 2 and all(name.startswith("fsd-lane") for name in seen)
    assert torch.get_num_threads() == 2  # the caller's thread count is restored
    assert len(got) == len(want) == 3
    for g, w in zip(got, want, strict=True):
        assert len(g.boxes) == len(w.boxes) > 0
        og, ow = np.argsort(-g.scores, kind="stable"), np.argsort(-w.scores, kind="stable")
        np.testing.assert_allclose(g.scores[og], w.scores[ow], atol=1e-4)
        np.testing.assert_allclose(g.boxes[og], w.boxes[ow], atol=1e-3)
        assert np.array_equal(g.labels[og], w.labels[ow])


def test_lanes_are_validated_and_capped(two_threads):
    with pytest.raises(ValueError, match="lanes"):
        _detector(0)
    det = _detector(8)
    assert det.lanes_for(5) == 2  # never more lanes than threads
    assert det.predict([]) == []


def test_shipped_detector_gives_a_cloud_the_same_boxes_at_any_batch_lane_or_thread_count():
    """On CPU each cloud gets its own forward: batched matmuls round differently, and the shipped model's
    thresholds turned that into other boxes in 15 of 40 simulated frames before (docs/BENCHMARKS.md)."""
    from fsd.detector import load_detector
    from fsd.sim import SimConfig, SimDataset

    clouds = [SimDataset("test", 4, SimConfig.training())[i].points for i in range(4)]
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        det = load_detector("cpu")
        det.lanes = 1
        alone = [det.predict([c])[0] for c in clouds]
        batched = det.predict(clouds)
        torch.set_num_threads(2)
        det.lanes = None
        laned = det.predict(clouds)
    finally:
        torch.set_num_threads(before)
    for a, b, c in zip(alone, batched, laned, strict=True):
        assert len(a.boxes) == len(b.boxes) == len(c.boxes) > 0
        np.testing.assert_array_equal(a.boxes, b.boxes)  # same thread count: bit for bit
        np.testing.assert_allclose(a.boxes, c.boxes, atol=1e-4)
        np.testing.assert_array_equal(a.labels, c.labels)
