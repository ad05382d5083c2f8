"""Mount estimate from the data (fsd.data.calibrate) on the real fixtures' raw clouds and on bad input."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from fsd.data.calibrate import (
    CalibrationWarning,
    MountCalibrator,
    calibrate_frame,
    detect_intensity_scale,
    estimate_mount,
    mount_transform,
)
from fsd.data.raw import load_info_pickle
from fsd.data.readers import read_frame
from fsd.structures import transform_points

NUS = "nuscenes/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"
NUS_INFO = "nuscenes/n015-2018-07-24-11-22-45+0800.pkl"
AV2_LIDAR = "av2/sensor/val/7fab2350-7eaf-3b7e-a39d-6937a4c1bede/sensors/lidar"


def kitti_raw(real_dir, i: int) -> np.ndarray:
    return np.fromfile(real_dir / f"kitti/training/velodyne/{i:06d}.bin", "<f4").reshape(-1, 4)


def av2_raw(path) -> np.ndarray:
    feather = pytest.importorskip("pyarrow.feather")
    t = feather.read_table(path)
    return np.stack([t.column(c).to_numpy().astype(np.float32) for c in ("x", "y", "z", "intensity")], 1)


def normal(est) -> np.ndarray:
    """The measured ground normal [3] in the sensor frame."""
    return mount_transform(0.0, est.roll, est.pitch)[2, :3]


def angle_deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b), -1.0, 1.0))))


def test_kitti_raw_scans(real_dir):
    """Each raw HDL-64E scan: height within 0.1 m of 1.73; the 4-scan window also within 1 deg of level.

    Measured per scan (height m, roll, pitch deg): 000000 1.730 -0.64 +0.77; 000001 1.749 +0.16 +0.70;
    000002 1.694 -0.60 +0.25; 000003 1.798 +3.52 +0.76 (the road there rises 0.3 m over 6 m to the
    right: the estimate follows the local ground). One scan is not "within 1 deg of level" by itself.
    """
    cal = MountCalibrator(window=4)
    for i in range(4):
        est = cal.update(kitti_raw(real_dir, i))
        assert est.ok and abs(est.height - 1.73) < 0.1, est.summary()
        assert est.intensity_scale == 1.0 and est.num_ground_points > 10000
    win = cal.estimate()
    assert win.ok and win.num_clouds == 4, win.summary()
    assert abs(win.height - 1.73) < 0.1 and np.degrees(win.tilt) < 1.0, win.summary()


def test_nuscenes_raw_sweep(real_dir):
    """LIDAR_TOP (x right): height within 0.1 m of 1.80, ground normal within 1 deg of lidar2ego's up axis.

    The LIDAR_TOP is mounted 1.43 deg off the ego frame (lidar2ego); measured 1.838 m, roll -1.56, pitch
    +0.18 deg (1.57 deg from the sensor's own z, 0.3 deg from the ego's up axis).
    """
    raw = np.fromfile(real_dir / NUS, "<f4").reshape(-1, 5)
    est = estimate_mount(raw)
    assert est.ok and abs(est.height - 1.80) < 0.1, est.summary()
    assert est.intensity_scale == 255.0
    lidar2ego = np.asarray(load_info_pickle(real_dir / NUS_INFO)["data_list"][0]["lidar_points"]["lidar2ego"])
    ego_up = lidar2ego[:3, :3].T @ [0.0, 0.0, 1.0]  # the ego frame's up axis in LIDAR_TOP coordinates
    assert angle_deg(normal(est), ego_up) < 1.0, est.summary()
    # the reader's "auto" levels in the sensor frame, then turns by -90 deg about z
    auto = read_frame(real_dir / NUS, ground_z_offset="auto")
    np.testing.assert_allclose(auto.canonical_from_sensor[:3, 3], [0, 0, est.height], atol=1e-9)
    np.testing.assert_allclose(auto.canonical_from_sensor[:3, :3] @ normal(est), [0, 0, 1], atol=1e-9)


def test_av2_raw_sweeps(real_dir):
    """Ego frame: height within 0.1 m of 0.40 (measured 0.334 / 0.332), within 1 deg of level, 8-bit."""
    paths = sorted((real_dir / AV2_LIDAR).glob("*.feather"))
    assert len(paths) == 2
    cal = MountCalibrator(window=2, min_clouds=2)
    for p in paths:
        est = cal.update(av2_raw(p))
        assert est.ok and abs(est.height - 0.40) < 0.1 and np.degrees(est.tilt) < 1.0, est.summary()
        assert est.intensity_scale == 255.0
    win = cal.estimate()
    assert win.ok and win.num_clouds == 2 and abs(win.height - 0.40) < 0.1, win.summary()


def test_tilted_mount_is_recovered(real_dir):
    """A real scan turned 3 deg (about an axis between x and y): the estimate levels it back."""
    raw = kitti_raw(real_dir, 1)
    base = estimate_mount(raw)
    axis = np.array([1.0, 2.0, 0.0]) / np.sqrt(5.0)
    th = np.radians(3.0)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * k @ k  # Rodrigues
    tilted = raw.copy()
    tilted[:, :3] = raw[:, :3] @ rot.T
    est = estimate_mount(tilted)
    assert est.ok and 2.0 < np.degrees(est.tilt) < 5.0, est.summary()
    assert angle_deg(normal(est), rot @ normal(base)) < 0.2
    assert abs(est.height - base.height) < 0.02
    levelled = transform_points(tilted, est.canonical_from_sensor)
    again = estimate_mount(levelled - [0, 0, est.height, 0])  # levelled, origin back at the sensor
    assert again.ok and np.degrees(again.tilt) < 0.2 and abs(again.height - est.height) < 0.02, (
        again.summary()
    )


def test_bad_input_falls_back_to_identity(real_dir):
    raw = kitti_raw(real_dir, 1)
    rng = np.random.default_rng(0)
    walls = np.column_stack(
        [
            np.r_[rng.uniform(-15, 15, 5000), np.full(5000, 8.0)],
            np.r_[np.full(5000, 8.0), rng.uniform(-15, 15, 5000)],
        ]
    )
    walls = np.column_stack([walls, rng.uniform(-1.5, 3.0, len(walls))])
    tilt20 = mount_transform(0.0, np.radians(20.0), 0.0)[:3, :3]
    cases = {
        "empty": (np.zeros((0, 4), np.float32), "no_ground", "only 0 points"),
        "walls only": (walls, "no_ground", "ground"),
        "all above the sensor": (raw + [0, 0, 5.0, 0], "above_sensor", "above the sensor"),
        "tilted 20 deg": (np.c_[raw[:, :3] @ tilt20.T, raw[:, 3]], "tilt_limit", "limit 10 deg"),
    }
    for name, (pts, status, words) in cases.items():
        est = estimate_mount(pts)
        assert est.status == status and words in est.reason, (name, est.summary())
        assert not est.ok and est.confidence == 0.0
        np.testing.assert_array_equal(est.canonical_from_sensor, np.eye(4))
        assert "using the identity transform" in est.summary()
    with pytest.raises(ValueError, match=r"\[N, >=3\]"):
        estimate_mount(np.zeros((5, 2)))


def test_reader_auto_warns_and_keeps_default(tmp_path):
    rng = np.random.default_rng(1)
    np.save(
        tmp_path / "sky.npy", np.column_stack([rng.uniform(-14, 14, (20000, 2)), rng.uniform(2, 4, 20000)])
    )
    with pytest.warns(CalibrationWarning, match="above the sensor.*level mount 0 m"):
        f = read_frame(tmp_path / "sky.npy", ground_z_offset="auto")
    np.testing.assert_array_equal(f.canonical_from_sensor, np.eye(4))


def test_reader_auto_and_calibrate_frame(real_dir, tmp_path):
    """A KITTI scan copied out of its layout is a plain .bin: 'auto' and calibrate_frame level and lift it."""
    src = real_dir / "kitti/training/velodyne/000001.bin"
    (tmp_path / "scan.bin").write_bytes(src.read_bytes())
    plain = read_frame(tmp_path / "scan.bin")
    np.testing.assert_array_equal(plain.canonical_from_sensor, np.eye(4))
    est = estimate_mount(kitti_raw(real_dir, 1))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        auto = read_frame(tmp_path / "scan.bin", ground_z_offset="auto")
    np.testing.assert_allclose(auto.canonical_from_sensor, est.canonical_from_sensor)
    levelled, est2 = calibrate_frame(plain)
    assert est2.ok and est2.height == est.height
    np.testing.assert_allclose(levelled.points, auto.points, atol=1e-5)
    with pytest.raises(ValueError, match="file's own frame"):
        calibrate_frame(read_frame(src))  # the KITTI reader already moved it


def test_calibrator_window_states(real_dir):
    raw = kitti_raw(real_dir, 1)
    cal = MountCalibrator(window=6, min_clouds=3)
    assert cal.estimate().status == "pending" and cal.estimate().num_clouds == 0
    cal.update(raw)
    cal.update(raw)
    est = cal.estimate()
    assert est.status == "pending" and "2 of the 3" in est.reason and np.isfinite(est.height)
    np.testing.assert_array_equal(est.canonical_from_sensor, np.eye(4))
    cal.update(raw)
    assert cal.estimate().ok and cal.estimate().num_clouds == 3
    # a ground plane that keeps moving (mount shaking 0.3 m) is reported, not averaged
    moving = MountCalibrator(window=6)
    for k in range(6):
        moving.update(raw + [0, 0, 0.3 * (k % 2), 0])
    est = moving.estimate()
    assert est.status == "unstable" and "moves between clouds" in est.reason, est.summary()
    np.testing.assert_array_equal(est.canonical_from_sensor, np.eye(4))
    # ground lost in most clouds
    lost = MountCalibrator(window=5)
    for k in range(5):
        lost.update(raw if k < 2 else raw[:10])
    est = lost.estimate()
    assert est.status == "unstable" and "2 of 5" in est.reason
    # never any ground: the clouds' own status
    sky = MountCalibrator(window=3)
    sky.update(raw + [0, 0, 5.0, 0])
    assert sky.estimate().status == "above_sensor"
    with pytest.raises(ValueError, match="min_clouds"):
        MountCalibrator(window=2, min_clouds=3)


def test_calibrator_intensity_scale_over_window(real_dir):
    raw = kitti_raw(real_dir, 1)
    cal = MountCalibrator(window=3, min_clouds=1)
    cal.update(np.c_[raw[:, :3], raw[:, 3] * 200])
    assert cal.estimate().intensity_scale == 255.0
    cal.update(np.c_[raw[:, :3], raw[:, 3] * 3000])
    assert cal.estimate().intensity_scale == 65535.0


def test_detect_intensity_scale():
    assert detect_intensity_scale(np.array([0.0, 0.99])) == 1.0
    assert detect_intensity_scale(np.array([0, 255], np.uint8)) == 255.0
    assert detect_intensity_scale(np.array([0, 4000], np.uint16)) == 65535.0
    assert detect_intensity_scale(np.array([0, 70000.0, np.nan])) == 70000.0
    assert detect_intensity_scale(np.zeros(0)) == 1.0
