"""The demo's sizing (rate and sweeps from a timed sweep) and the detections/latency pairing of its table."""

from __future__ import annotations

import pytest

from schemas import LatencyV1
from service.demo import DEMO_LOAD, DemoSummary, plan_frames, plan_rate
from service.tools import DetectionPairs


@pytest.mark.parametrize("infer_ms, sensors", [(20.0, 1), (130.0, 1), (463.0, 1), (700.0, 2), (3300.0, 1)])
def test_plan_rate_keeps_the_worker_below_the_load_and_is_capped_at_10_hz(infer_ms, sensors):
    rate = plan_rate(infer_ms, sensors)
    assert 0.1 <= rate <= 10.0
    assert rate * sensors * infer_ms / 1000.0 <= DEMO_LOAD + 1e-9 or rate == 0.1
    # not needlessly slow: one more step of the rounding would overload the worker (or hit the cap)
    step = 0.5 if rate >= 1.0 else 0.1
    assert rate == 10.0 or (rate + step) * sensors * infer_ms / 1000.0 > DEMO_LOAD - 1e-9


def test_plan_rate_of_a_fast_machine_is_a_real_sensor_rate_and_of_a_busy_one_still_a_row_per_few_seconds():
    assert plan_rate(20.0, 1) == 10.0
    assert plan_rate(463.0, 1) == 1.5
    assert plan_rate(3300.0, 1) == 0.2


def test_plan_frames_fills_about_twenty_seconds_within_bounds():
    assert plan_frames(1.5) == 30
    assert plan_frames(10.0) == 200
    assert plan_frames(0.1) == 5
    assert plan_frames(100.0) == 300


def _latency(sensor: str, seq: int) -> LatencyV1:
    return LatencyV1(
        worker_id="w",
        sensor_id=sensor,
        seq=seq,
        stamp_ns=1,
        decode_ms=0.1,
        queue_ms=0.2,
        batch_size=1,
        infer_ms=5.0,
        publish_ms=0.1,
        service_ms=6.0,
        age_ms=7.0,
    )


def test_detection_pairs_match_by_sensor_and_seq_in_either_order_and_bound_what_they_hold():
    pairs = DetectionPairs(limit=3)
    a, b = _latency("a", 1), _latency("b", 1)
    det_a = a.model_copy(update={})  # any message with sensor_id and seq stands in for the detections side
    assert pairs.add("latency", a) is None
    assert pairs.add("latency", b) is None
    got = pairs.add("detections", det_a)
    assert got is not None and got[0] is det_a and got[1] is a
    assert pairs.add("detections", _latency("b", 2)) is None  # same sensor, other seq: no pair
    for seq in range(10, 20):
        pairs.add("latency", _latency("c", seq))
    assert len(pairs.pending) == 3


def test_summary_explains_drops_and_whether_the_machine_keeps_up():
    s = DemoSummary(frames_in=30, frames_out=20, dropped=10, rate_hz=1.5, rate_why="--rate")
    s.infer_ms = [600.0, 620.0]
    text = "\n".join(s.lines())
    assert "dropped          10 (latest-wins)" in text and "keeps only each sensor's newest one" in text
    assert "cannot keep up with one 10 Hz LiDAR" in text and "1.5 Hz per sensor (--rate)" in text
    s = DemoSummary(dropped=0)
    s.infer_ms = [50.0]
    text = "\n".join(s.lines())
    assert "dropped on purpose" not in text and "keeps up with one 10 Hz LiDAR" in text
