"""Zero-config sensors through the worker (issue 17): raw clouds in, the mount estimated, shown and applied.

Raw KITTI / nuScenes / AV2 clouds (the sensor's own frame, as the files hold them) are published over real
zenoh on loopback without sensor settings: health shows each sensor's estimate and applies it once "ok";
an explicit sensor entry wins; a cloud with no ground in view is reported, not applied. With the shipped
detector, detections on a raw KITTI cloud with the estimate are compared with the configured cloud's.
Skipped when the real fixtures (../shared/data/real) are absent.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from service_helpers import REAL_DIR, start_worker
from test_worker import Outputs, cloud_publisher, settle

from schemas import DetectionsV1, HealthV1
from service import cli
from service.codec import encode_cloud

NUS = "nuscenes/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"
AV2_LIDAR = "av2/sensor/val/7fab2350-7eaf-3b7e-a39d-6937a4c1bede/sensors/lidar"
XYZI = ("x", "y", "z", "intensity")

#: Known heights: KITTI's Velodyne 1.73 m; nuScenes LIDAR_TOP and AV2's ego frame as the library measured
#: them on these fixtures (tests/data/test_calibrate.py: 1.838 m and 0.334 / 0.332 m).
KNOWN_HEIGHT = {"kitti": 1.73, "nus": 1.84, "av2": 0.33}


@pytest.fixture(scope="module")
def real_dir() -> Path:
    if not REAL_DIR.is_dir():
        pytest.skip(f"real LiDAR fixtures not found at {REAL_DIR}")
    return REAL_DIR


def kitti_raw(real_dir: Path, i: int) -> np.ndarray:
    return np.fromfile(real_dir / f"kitti/training/velodyne/{i:06d}.bin", "<f4").reshape(-1, 4)  # [N, 4]


def av2_raw(real_dir: Path) -> list[np.ndarray]:
    feather = pytest.importorskip("pyarrow.feather")
    out = []
    for path in sorted((real_dir / AV2_LIDAR).glob("*.feather")):
        t = feather.read_table(path)
        out.append(np.stack([t.column(c).to_numpy().astype(np.float32) for c in XYZI], 1))  # [N, 4]
    return out


def publish_each(
    session, out: Outputs, sensor: str, clouds, fields=XYZI, seq0: int = 0
) -> list[DetectionsV1]:
    """Publish clouds one at a time, each after the previous one's detections (no latest-wins drop)."""
    pub = cloud_publisher(session, sensor)
    dets = []
    for k, pts in enumerate(clouds):
        pub.put(encode_cloud(pts, sensor, "sensor", 1, seq0 + k, fields))
        got = out.collect(DetectionsV1, 1, timeout_s=120)
        assert len(got) == 1 and got[0].sensor_id == sensor and got[0].seq == seq0 + k, got
        dets.append(got[0])
    return dets


def sensor_stats(h: HealthV1, sensor: str):
    (s,) = [s for s in h.sensors if s.sensor_id == sensor]
    return s


@pytest.fixture(scope="module")
def worker(checkpoint, tmp_path_factory, real_dir):
    sensors = json.dumps([{"sensor_id": "kset", "z_offset": 1.5, "intensity_scale": 0.5}])
    w = start_worker(checkpoint, tmp_path_factory.mktemp("mount"), "--sensors", sensors, worker_id="mnt")
    yield w
    w.terminate()


def test_raw_clouds_without_settings_are_estimated_and_applied(worker, session_to, real_dir) -> None:
    session = session_to(worker.endpoint)
    out = Outputs(session)
    nus = np.fromfile(real_dir / NUS, "<f4").reshape(-1, 5)  # [N, 5]: x y z intensity ring
    av2 = av2_raw(real_dir)
    first = publish_each(session, out, "kitti", [kitti_raw(real_dir, 0)])
    m = sensor_stats(settle(session, worker.worker_id, 1), "kitti").mount
    assert (m.status, m.applied, m.num_clouds) == ("pending", False, 1), m  # reported, not applied yet
    assert "1 of the 3 clouds needed" in m.reason and abs(m.height_m - 1.73) < 0.1, m
    kitti = first + publish_each(session, out, "kitti", [kitti_raw(real_dir, i) for i in range(1, 4)], seq0=1)
    sent = {
        "kitti": (kitti, 4),
        "nus": (publish_each(session, out, "nus", [nus] * 3, (*XYZI, "ring")), 3),
        "av2": (publish_each(session, out, "av2", [*av2, av2[0]]), 3),
    }
    h = settle(session, worker.worker_id, sum(n for _, n in sent.values()))
    for sid, (dets, n) in sent.items():
        s = sensor_stats(h, sid)
        m = s.mount
        assert s.processed == n and m is not None, s
        assert (m.source, m.status, m.applied, s.unconfigured) == ("estimated", "ok", True, False), m
        assert abs(m.height_m - KNOWN_HEIGHT[sid]) < 0.1, m
        assert abs(m.roll_deg) < 2.0 and abs(m.pitch_deg) < 2.0, m
        assert m.intensity_scale == (1.0 if sid == "kitti" else 255.0), m
        assert m.num_clouds >= 3 and m.num_ground_points > 1000 and 0 < m.confidence <= 1, m
        assert all(d.frame_id == "sensor" for d in dets)
    log = worker.log()
    for sid in sent:  # once per status change: pending, then ok
        assert log.count(f"sensor {sid!r}") == 2, log
        assert f"sensor {sid!r} ('lidar/{sid}/points') has no --sensors entry; estimated mount ok" in log


def test_explicit_settings_override_the_estimate(worker, session_to, real_dir) -> None:
    session = session_to(worker.endpoint)
    out = Outputs(session)
    publish_each(session, out, "kset", [kitti_raw(real_dir, i) for i in range(3)])
    s = sensor_stats(settle(session, worker.worker_id, 3), "kset")
    m = s.mount
    assert (m.source, m.status, m.applied, s.unconfigured) == ("settings", "ok", True, False), m
    assert (m.height_m, m.roll_deg, m.pitch_deg, m.intensity_scale) == (1.5, 0.0, 0.0, 2.0), m
    assert (m.num_clouds, m.num_ground_points, m.confidence) == (0, 0, 1.0)
    assert "'kset'" not in worker.log()


def test_no_ground_in_view_is_reported_not_applied(worker, session_to, real_dir) -> None:
    """A scan whose 3-15 m ring is empty (e.g. a blocked view), and one lifted 5 m (all above the sensor)."""
    session = session_to(worker.endpoint)
    out = Outputs(session)
    raw = kitti_raw(real_dir, 1)
    r = np.hypot(raw[:, 0], raw[:, 1])
    cases = {"blind": (raw[(r < 3) | (r > 15)], "no_ground", "no ground in view"),
             "sky": (raw + np.float32([0, 0, 5, 0]), "above_sensor", "above the sensor")}  # fmt: skip
    for sid, (pts, _, _) in cases.items():
        publish_each(session, out, sid, [pts] * 3)
    h = settle(session, worker.worker_id, 6)
    log = worker.log()
    for sid, (_, status, words) in cases.items():
        s = sensor_stats(h, sid)
        m = s.mount
        assert (m.source, m.status, m.applied, s.unconfigured) == ("estimated", status, False, True), m
        assert words in m.reason and m.confidence == 0.0 and m.num_clouds == 3, m
        assert s.processed == 3  # still served, in the cloud's frame as given (identity)
        assert log.count(f"sensor {sid!r}") == 1 and f"warning: sensor {sid!r}" in log, log
        assert "using the identity transform" in log


def test_a_later_unstable_estimate_holds_the_last_ok_one(worker, session_to, real_dir) -> None:
    """3 level scans (ok), then the scan lifted 0.3 m: the 6th cloud makes the window of 10 unstable (3 vs 3).

    Health says unstable, held, still applied at the ok height; the log says so once. After the ok estimate
    a cloud is refitted once per 1 s period, hence the pauses.
    """
    session = session_to(worker.endpoint)
    out = Outputs(session)
    raw = kitti_raw(real_dir, 1)
    publish_each(session, out, "khold", [raw] * 3)
    assert sensor_stats(settle(session, worker.worker_id, 3), "khold").mount.status == "ok"
    for k in range(3, 6):
        time.sleep(1.1)
        publish_each(session, out, "khold", [raw + np.float32([0, 0, 0.3, 0])], seq0=k)
    s = sensor_stats(settle(session, worker.worker_id, 6), "khold")
    m = s.mount
    assert (m.source, m.status, m.applied, m.held) == ("estimated", "unstable", True, True), m
    assert not s.unconfigured, s  # a transform is applied
    assert "moves between clouds" in m.reason and abs(m.height_m - 1.75) < 0.1 and m.confidence > 0, m
    log = worker.log()
    assert log.count("sensor 'khold'") == 3, log  # pending, ok, unstable (held)
    assert (
        "warning: sensor 'khold' ('lidar/khold/points') has no --sensors entry; estimated mount unstable: the "
        "ground plane moves between clouds" in log
    ), log
    assert "; the last ok transform is kept (mount ok: height 1.7" in log, log


def test_no_calibrate_flag(monkeypatch: pytest.MonkeyPatch) -> None:
    import service.worker

    seen = []
    monkeypatch.setattr(service.worker, "run_worker", lambda settings: seen.append(settings) or 0)
    assert cli.main(["run", "--listen", "tcp/127.0.0.1:0"]) == 0
    assert (
        cli.main(["run", "--no-calibrate", "--calibrate-period-s", "2.5", "--listen", "tcp/127.0.0.1:0"]) == 0
    )
    assert (seen[0].calibrate, seen[1].calibrate, seen[1].calibrate_period_s) == (True, False, 2.5)


def test_shipped_detector_on_raw_kitti_with_the_estimate_matches_the_configured_cloud(
    tmp_path, session_to, real_dir
) -> None:
    """Counts within 10% of the configured cloud's (KITTI reader: z + 1.73), scan by scan, same worker.

    The raw sensor first gets its estimate from scans 0-2; then scans 0-3 go to both sensors. Issue 17's
    "same boxes within 0.2 m" is not asserted: the shipped detector moves boxes more than that for a 1 cm
    lift (tests/data/test_calibrate_detect.py); the counts are printed.
    """
    sensors = json.dumps([{"sensor_id": "kcfg", "z_offset": 1.73}])
    # every box (--score-thresh 0, not the reporting threshold): the counts compared are those of all boxes
    w = start_worker("cpu", tmp_path, "--sensors", sensors, "--score-thresh", "0", worker_id="ship")
    try:
        session = session_to(w.endpoint)
        out = Outputs(session)
        scans = [kitti_raw(real_dir, i) for i in range(4)]
        publish_each(session, out, "kraw", scans[:3])
        m = sensor_stats(settle(session, w.worker_id, 3), "kraw").mount
        assert m.status == "ok" and m.applied, m
        raw = publish_each(session, out, "kraw", scans, seq0=3)
        cfg = publish_each(session, out, "kcfg", scans)
    finally:
        w.terminate()
    counts = [(len(a.boxes), len(b.boxes)) for a, b in zip(cfg, raw, strict=True)]
    strong = [
        (sum(x.score >= 0.3 for x in a.boxes), sum(x.score >= 0.3 for x in b.boxes))
        for a, b in zip(cfg, raw, strict=True)
    ]
    print(f"mount {m.height_m} m roll {m.roll_deg} pitch {m.pitch_deg}; configured vs estimated: {counts}; "
          f"score >= 0.3: {strong}")  # fmt: skip
    for a, b in counts:
        assert abs(a - b) <= 0.1 * a, counts


def test_fits_every_cloud_until_ok_then_once_per_period(real_dir) -> None:
    """In-process: decimation keeps the brightest point; an ok estimate is refitted once per period."""
    from service.mount import SensorMounts, calibration_points
    from service.settings import load_worker_settings

    scans = [kitti_raw(real_dir, i) for i in range(3)]
    nus = np.fromfile(real_dir / NUS, "<f4").reshape(-1, 5)
    small = calibration_points(nus, (*XYZI, "ring"), 10_000)
    assert len(small) <= 10_001 and small[:, 3].max() == nus[:, 3].max() and small.shape[1] == 4
    updates = []
    mounts = SensorMounts(load_worker_settings(worker_id="t"), lambda *a: updates.append(a[2:]))
    for k, t in enumerate([0.0, 0.1, 0.2, 0.5, 1.3]):
        tf = mounts.transform_for("k", "lidar/k/points", scans[k % 3], XYZI, now_s=t)
        assert tf.is_identity == (k < 2)
    m = mounts.get("k", "lidar/k/points")
    assert m is not None and m.fitted == 4 and m.estimate.ok  # 0.5 s: within the 1 s period, not refitted
    assert [changed for _, changed in updates] == [False, True, False, True, False]  # pending, ok once each
    np.testing.assert_allclose(tf.canonical_from_sensor, m.estimate.canonical_from_sensor)
    assert tf.intensity_scale == 1.0
