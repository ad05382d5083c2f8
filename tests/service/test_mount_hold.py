"""A sensor's last ok mount estimate is held through later estimates that are not ok; echo shows the mount.

In-process ``service.mount.SensorMounts`` with the real calibrator on a raw KITTI scan (sensor frame, ground
about 1.75 m below) and the same scan lifted 0.3 m: a window of 4 clouds, 2 agreeing for "ok", so 2 level
and 2 lifted clouds make it "unstable" (the plane moves between clouds). ``now_s`` steps past the refit
period so every cloud is fitted. The echo test publishes HealthV1 records built from the schemas on a
listening loopback session and runs ``run_echo`` against it. Skipped (the mount tests) without the real
fixtures (../shared/data/real).
"""

from __future__ import annotations

import io
import signal
import threading
import time

import numpy as np
import pytest
import zenoh
from service_helpers import REAL_DIR, free_port
from test_client import detections

from schemas import DiagnosticV1, HealthV1, LatencyV1, MountV1, SensorStatsV1
from service.convert import mount_message
from service.mount import SensorMount, SensorMounts
from service.predictor import SensorTransform
from service.settings import load_client_settings, load_worker_settings
from service.tools import run_echo
from service.transport import JSON, open_session

XYZI = ("x", "y", "z", "intensity")
KEY = "lidar/k/points"
LIFT = np.float32([0, 0, 0.3, 0])  # the sensor moved 0.3 m down: the ground is 0.3 m nearer


@pytest.fixture(scope="module")
def level() -> np.ndarray:
    if not REAL_DIR.is_dir():
        pytest.skip(f"real LiDAR fixtures not found at {REAL_DIR}")
    return np.fromfile(REAL_DIR / "kitti/training/velodyne/000001.bin", "<f4").reshape(-1, 4)  # [N, 4]


class Feed:
    """One sensor's SensorMounts (window 4, 2 clouds for ok), each cloud fitted, every update recorded."""

    def __init__(self, **settings):
        self.changes: list[tuple[str, bool]] = []  # (status, changed) per on_update after a fit
        self.mounts = SensorMounts(
            load_worker_settings(worker_id="t", **settings), self._updated, window=4, min_clouds=2
        )
        self.now_s = 0.0

    def _updated(self, sensor_id: str, key: str, mount: SensorMount, changed: bool) -> None:
        self.changes.append((mount.status, changed))

    def __call__(self, points: np.ndarray) -> SensorTransform:
        self.now_s += 2.0  # past the 1 s refit period: every cloud is fitted
        return self.mounts.transform_for("k", KEY, points, XYZI, now_s=self.now_s)

    @property
    def mount(self) -> SensorMount:
        mount = self.mounts.get("k", KEY)
        assert mount is not None
        return mount


def held_after_ok(feed: Feed, level: np.ndarray) -> SensorTransform:
    """Level, level (ok), lifted (still ok: the median holds), lifted (unstable): the hold begins."""
    assert feed(level).is_identity  # pending: 1 of the 2 clouds needed
    assert not feed(level).is_identity and feed.mount.estimate.ok
    ok_tf = feed(level + LIFT)
    assert feed.mount.estimate.ok and abs(ok_tf.canonical_from_sensor[2, 3] - 1.75) < 0.1, ok_tf
    tf = feed(level + LIFT)
    assert feed.mount.estimate.status == "unstable" and "moves between clouds" in feed.mount.estimate.reason
    assert not tf.is_identity, "an unstable refit dropped the ok transform"
    np.testing.assert_array_equal(tf.canonical_from_sensor, ok_tf.canonical_from_sensor)
    assert tf.intensity_scale == ok_tf.intensity_scale == 1.0
    return ok_tf


def test_ok_then_unstable_keeps_the_last_ok_transform_and_reports_held(level) -> None:
    feed = Feed()
    ok_tf = held_after_ok(feed, level)
    m = feed.mount
    assert m.held and m.applied and m.status == "unstable" and m.last_ok is not None and m.last_ok.ok
    msg = mount_message(m)
    assert (msg.source, msg.status, msg.applied, msg.held) == ("estimated", "unstable", True, True), msg
    assert "moves between clouds" in msg.reason, msg
    # the values are those applied: the held ok estimate's (about 1.75 m, level), not the unstable window's
    assert msg.height_m == round(m.last_ok.height, 4) and abs(msg.height_m - 1.75) < 0.1, msg
    assert msg.num_clouds == m.last_ok.num_clouds and msg.confidence > 0, msg
    # a further unstable refit keeps holding, and is not a status change
    tf = feed(level)  # [level, lifted, lifted, level]: still moving
    assert feed.mount.held and feed.mount.estimate.status == "unstable"
    np.testing.assert_array_equal(tf.canonical_from_sensor, ok_tf.canonical_from_sensor)
    assert feed.changes == [  # first sight, then each fit: the hold's start is one change
        ("pending", False), ("pending", True), ("ok", True), ("ok", False), ("unstable", True), ("unstable", False)
    ]  # fmt: skip


def test_unstable_before_any_ok_stays_identity(level) -> None:
    feed = Feed()
    for k in range(4):  # a mount sliding 0.15 m per cloud: no two clouds agree
        assert feed(level + k * LIFT / 2).is_identity
    m = feed.mount
    assert m.status == "unstable" and not m.held and not m.applied and m.last_ok is None
    msg = mount_message(m)
    assert (msg.status, msg.applied, msg.held, msg.confidence) == ("unstable", False, False, 0.0), msg


def test_a_new_ok_estimate_replaces_the_held_one(level) -> None:
    feed = Feed()
    held_tf = held_after_ok(feed, level)
    assert feed.mount.held
    tf = feed(level + LIFT)  # [level, lifted, lifted, lifted]: agrees again, on the lifted ground
    m = feed.mount
    assert m.estimate.ok and not m.held and m.applied and m.last_ok is m.estimate
    np.testing.assert_array_equal(tf.canonical_from_sensor, m.estimate.canonical_from_sensor)
    lift = held_tf.canonical_from_sensor[2, 3] - tf.canonical_from_sensor[2, 3]
    assert abs(lift - 0.3) < 0.02, lift
    msg = mount_message(m)
    assert (msg.status, msg.applied, msg.held) == ("ok", True, False) and abs(msg.height_m - 1.45) < 0.1, msg


def test_explicit_settings_still_win(level) -> None:
    feed = Feed(sensors=[{"sensor_id": "k", "z_offset": 1.5, "intensity_scale": 0.5}])
    for points in (level, level, level + LIFT, level + LIFT):
        tf = feed(points)
        assert tf.canonical_from_sensor[2, 3] == 1.5 and tf.intensity_scale == 0.5
    m = feed.mount
    assert m.source == "settings" and m.calibrator is None and not m.held and m.applied
    msg = mount_message(m)
    assert (msg.source, msg.status, msg.applied, msg.held, msg.height_m) == ("settings", "ok", True, False, 1.5)  # fmt: skip


# ------------------------------------------------------------------------------------------------- echo


def health(worker_id: str, mounts: dict[str, MountV1 | None]) -> HealthV1:
    diag = DiagnosticV1(level="ok", message="m", warn_threshold_ms=200, error_after_ms=1000)
    sensors = tuple(
        SensorStatsV1(sensor_id=sid, key=f"lidar/{sid}/points", received=1, processed=1, dropped=0,
                      rejected=0, queue_depth=0, in_flight=0, mount=m)
        for sid, m in sorted(mounts.items())
    )  # fmt: skip
    return HealthV1(worker_id=worker_id, stamp_ns=1, state="ready", diagnostic=diag, uptime_s=1.0,
                    max_batch=1, max_wait_ms=0.0, sensors=sensors)  # fmt: skip


def mount(status="ok", held=False, height=1.7491, reason="", confidence=0.9) -> MountV1:
    return MountV1(source="estimated", status=status, reason=reason, applied=True, held=held, height_m=height,
                   roll_deg=-0.64, pitch_deg=0.77, intensity_scale=255.0, confidence=confidence,
                   num_clouds=3, num_ground_points=30000)  # fmt: skip


@pytest.fixture
def restore_signals():
    """run_echo installs SIGINT / SIGTERM handlers (it runs in the main thread): put pytest's back."""
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    yield
    for sig, handler in saved.items():
        signal.signal(sig, handler)


def test_echo_prints_each_sensor_mount_once_per_change(restore_signals) -> None:
    """Refits that read the same (height to 1 cm, a reason with other numbers) print nothing new."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = open_session(load_client_settings(listen=[endpoint], connect=[]))
    block = zenoh.CongestionControl.BLOCK
    pubs = {k: bus.declare_publisher(f"fsd/{k}", encoding=JSON, congestion_control=block)
            for k in ("health", "detections", "latency")}  # fmt: skip
    out = io.StringIO()
    moving = "the ground plane moves between clouds: median deviation {} m in height"
    later = [
        health("w0", {"k": mount(height=1.7493), "blind": None}),  # the same to 1 cm: not shown again
        health("w1", {"k": mount()}),  # another worker's report of the sensor: its own line
        health("w0", {"k": mount("unstable", True, reason=moving.format("0.150"), confidence=0.9)}),
        health("w0", {"k": mount("unstable", True, reason=moving.format("0.152"), confidence=0.9)}),
        health("w0", {"k": mount("unstable", True, reason=moving.format("0.149"), confidence=0.9)}),
        health("w0", {"k": mount(height=1.45)}),  # a new ok estimate
    ]

    def feed() -> None:
        deadline = time.monotonic() + 20.0
        first = health("w0", {"k": mount(), "blind": None}).model_dump_json()
        while "[mount]" not in out.getvalue() and time.monotonic() < deadline:  # until echo listens
            pubs["health"].put(first)
            time.sleep(0.05)
        for msg in later:
            pubs["health"].put(msg.model_dump_json())
        while "height 1.45 m" not in out.getvalue() and time.monotonic() < deadline:  # the last one shown
            time.sleep(0.05)
        pubs["latency"].put(LatencyV1(worker_id="w0", sensor_id="k", seq=1, stamp_ns=1, decode_ms=0.1,
                                      queue_ms=0.1, batch_size=1, infer_ms=1.0, publish_ms=0.1,
                                      service_ms=1.3, age_ms=2.0).model_dump_json())  # fmt: skip
        pubs["detections"].put(detections(1, "k").model_dump_json())  # the one detection row ends echo

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    try:
        settings = load_client_settings(connect=[endpoint], listen=[])
        assert run_echo(settings, count=1, duration_s=30.0, show_health=True, out=out) == 0
    finally:
        feeder.join(25.0)
        for pub in pubs.values():
            pub.undeclare()
        bus.close()
    lines = out.getvalue().splitlines()
    mounts = [line for line in lines if line.startswith("[mount]")]
    assert mounts == [
        "[mount] w0 k: estimated ok, applied; height 1.75 m, roll -0.6 deg, pitch +0.8 deg, intensity /255",
        "[mount] w1 k: estimated ok, applied; height 1.75 m, roll -0.6 deg, pitch +0.8 deg, intensity /255",
        "[mount] w0 k: estimated unstable, held: the last ok transform stays applied; height 1.75 m, roll "
        "-0.6 deg, pitch +0.8 deg, intensity /255 (" + moving.format("0.150") + ")",
        "[mount] w0 k: estimated ok, applied; height 1.45 m, roll -0.6 deg, pitch +0.8 deg, intensity /255",
    ], lines
    assert sum(line.startswith("[health]") for line in lines) >= 1 + len(later), lines
    assert lines[-1].startswith("k ") and "[mount]" not in lines[-1], lines  # the detection row, last
