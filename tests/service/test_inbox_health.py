"""Latest-wins inbox, micro-batcher, counters and the Autoware-style processing diagnostic."""

from __future__ import annotations

import threading
import time

import pytest

from service.health import Monitor, ProcessingDiagnostic
from service.inbox import LatestInbox, collect_batch


def test_latest_wins_drops_oldest_and_reports_it() -> None:
    inbox: LatestInbox[int] = LatestInbox(depth=1)
    assert inbox.put("a", 1) is None
    assert inbox.put("a", 2) == 1
    assert inbox.put("a", 3) == 2
    assert inbox.take(10) == [("a", 3)]
    assert inbox.take(10) == []


def test_depth_k_keeps_the_newest_k() -> None:
    inbox: LatestInbox[int] = LatestInbox(depth=3)
    dropped = [inbox.put("a", i) for i in range(6)]
    assert dropped == [None, None, None, 0, 1, 2]
    assert [v for _, v in inbox.take(10)] == [3, 4, 5]


def test_take_serves_never_served_sensors_in_arrival_order_then_least_recently_served() -> None:
    inbox: LatestInbox[str] = LatestInbox(depth=2)
    for sid, v in [("b", "b0"), ("a", "a0"), ("b", "b1"), ("c", "c0")]:
        inbox.put(sid, v)
    # b and a were never served (arrival order); then c (never served) goes before b (served just now).
    assert inbox.take(3) == [("b", "b0"), ("a", "a0"), ("c", "c0")]
    assert inbox.take(3) == [("b", "b1")]


@pytest.mark.parametrize("num_sensors, max_batch", [(6, 4), (5, 2), (7, 3), (4, 4), (9, 1)])
def test_overloaded_sensors_are_each_served_every_ceil_s_over_b_batches(num_sensors, max_batch) -> None:
    """Defect 1 of issue 13: more sensors than the batch, each sending a fresh cloud every cycle.

    Every replacement is a new arrival; the sensors whose clouds land last in each cycle must still be
    served at least once every ceil(S / B) batches (oldest-arrival order served f0-f3 forever).
    """
    inbox: LatestInbox[int] = LatestInbox(depth=1)
    sensors = [f"f{i}" for i in range(num_sensors)]
    bound = -(-num_sensors // max_batch)
    last_batch = {sid: -1 for sid in sensors}
    for n in range(60):  # the model is slower than the input: every sensor sends a cloud per batch
        for sid in sensors:
            inbox.put(sid, n)
        batch = collect_batch(inbox, max_batch, 0.0, poll_s=0.0)
        assert len(batch) == max_batch and len({sid for sid, _ in batch}) == max_batch
        for sid, item in batch:
            assert item == n  # latest wins: the cloud served is the newest of its sensor
            last_batch[sid] = n
        for sid in sensors:
            assert n - last_batch[sid] < bound, (n, sid, last_batch)


def test_collect_batch_fills_up_to_max_batch_within_max_wait() -> None:
    inbox: LatestInbox[int] = LatestInbox(depth=1)
    assert collect_batch(inbox, 4, 0.01, poll_s=0.01) == []

    def feeder() -> None:
        for i, sid in enumerate("abc"):
            inbox.put(sid, i)
            time.sleep(0.01)

    thread = threading.Thread(target=feeder)
    t0 = time.monotonic()
    thread.start()
    batch = collect_batch(inbox, 4, 0.5, poll_s=1.0)
    thread.join()
    assert [sid for sid, _ in batch] == ["a", "b", "c"]  # waited for all three
    assert time.monotonic() - t0 >= 0.5 - 0.05  # then the rest of max_wait for a fourth

    for sid in "abcdef":
        inbox.put(sid, 0)
    assert len(collect_batch(inbox, 4, 5.0)) == 4  # full batch returns at once
    assert len(collect_batch(inbox, 4, 0.0)) == 2


def test_closed_inbox_wakes_waiters() -> None:
    inbox: LatestInbox[int] = LatestInbox()
    threading.Timer(0.05, inbox.close).start()
    t0 = time.monotonic()
    assert inbox.wait(5.0) is False
    assert time.monotonic() - t0 < 2.0


def test_counters_add_up_at_every_step() -> None:
    m = Monitor("w", 200, 1000, 4, 5)

    def identity() -> None:
        for s in m.health().sensors:
            assert s.received == s.processed + s.dropped + s.rejected + s.queue_depth + s.in_flight

    from schemas import ErrorV1

    err = ErrorV1(worker_id="w", stamp_ns=0, key="k", code="decode", reason="r")
    for step in [
        lambda: m.queued("a", "k", displaced=False),
        lambda: m.queued("a", "k", displaced=True),
        lambda: m.rejected("a", "k", err),
        lambda: m.taken(["a"]),
        lambda: m.processed("a", 5, 10),
        lambda: m.queued("a", "k", displaced=False),
        lambda: m.taken(["a"]),
        lambda: m.rejected("a", "k", err, in_flight=True),
        lambda: m.queued("a", "k", displaced=False),
        lambda: m.discarded(["a"]),
    ]:
        step()
        identity()
    (a,) = m.health().sensors
    assert (a.received, a.processed, a.dropped, a.rejected) == (5, 1, 2, 2)
    assert (a.last_seq, a.last_stamp_ns, m.health().last_error) == (5, 10, err)


def test_diagnostic_ok_warn_error_and_recovery() -> None:
    d = ProcessingDiagnostic(warn_ms=100, error_after_ms=1000)
    assert d.report(0).level == "ok"
    d.update(50, now_ns=0)
    assert d.report(0).level == "ok"
    d.update(150, now_ns=1_000_000_000)
    assert d.report(1_500_000_000).level == "warn"
    d.update(150, now_ns=1_900_000_000)
    assert d.report(1_900_000_000).level == "warn"  # over for 0.9 s
    assert d.report(2_100_000_000).level == "error"  # over for 1.1 s
    d.update(80, now_ns=2_200_000_000)
    assert d.report(2_200_000_000).level == "ok"
    d.fail("boom")
    assert d.report().level == "error" and "boom" in d.report().message


@pytest.mark.parametrize("depth", [0, -1])
def test_inbox_depth_must_be_positive(depth: int) -> None:
    with pytest.raises(ValueError):
        LatestInbox(depth)


def test_batches_hold_one_cloud_per_sensor_when_latest_wins() -> None:
    inbox: LatestInbox[int] = LatestInbox(depth=1)
    inbox.put("a", 0)

    def feeder() -> None:
        time.sleep(0.02)
        inbox.put("a", 1)  # newer cloud of a sensor already in the batch: waits for the next batch
        time.sleep(0.02)
        inbox.put("b", 0)

    thread = threading.Thread(target=feeder)
    thread.start()
    batch = collect_batch(inbox, 4, 0.3, poll_s=1.0)
    thread.join()
    assert batch == [("a", 0), ("b", 0)]
    assert collect_batch(inbox, 4, 0.0) == [("a", 1)]


def test_deeper_inbox_may_batch_one_sensor_several_times() -> None:
    inbox: LatestInbox[int] = LatestInbox(depth=3)
    for i in range(3):
        inbox.put("a", i)
    assert collect_batch(inbox, 4, 0.0, one_per_sensor=False) == [("a", 0), ("a", 1), ("a", 2)]
    for i in range(3):
        inbox.put("a", i)
    assert collect_batch(inbox, 4, 0.0, one_per_sensor=True) == [("a", 0)]
