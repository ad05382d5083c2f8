"""Argoverse 2 reader against the real fixture log: interior-point counts, yaw, classes, ground."""

from __future__ import annotations

import numpy as np
import pytest

from fsd.data.av2 import AV2_GROUND_Z_OFFSET, av2_label, av2_sweep_timestamps, read_av2_sweep
from fsd.structures import CLASS_NAMES, Detections, wrap_angle

feather = pytest.importorskip("pyarrow.feather")

LOG = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
STAMPS = (315966265259836000, 315966265360032000)


@pytest.fixture(scope="module")
def log_dir(real_dir):
    return real_dir / "av2" / "sensor" / "val" / LOG


@pytest.fixture(scope="module")
def frames(log_dir):
    return {ts: read_av2_sweep(log_dir, ts) for ts in STAMPS}


def _rows(log_dir, ts):
    table = feather.read_table(log_dir / "annotations.feather").to_pylist()
    return [r for r in table if r["timestamp_ns"] == ts]


@pytest.mark.parametrize("ts", STAMPS)
def test_counts_match_num_interior_pts(frames, log_dir, points_in_boxes, ts):
    frame = frames[ts]
    stored = [r["num_interior_pts"] for r in _rows(log_dir, ts)]
    assert len(frame.boxes) == len(stored) == 81
    np.testing.assert_array_equal(frame.num_points, stored)
    np.testing.assert_array_equal(points_in_boxes(frame.points, frame.boxes), stored)


@pytest.mark.parametrize("ts", STAMPS)
def test_boxes_round_trip_to_ego_frame(frames, log_dir, ts):
    """Canonical boxes moved back by sensor_from_canonical equal the annotation rows (yaw via a rotation matrix)."""
    frame = frames[ts]
    rows = _rows(log_dir, ts)
    back = Detections(frame.boxes, np.zeros(len(frame.boxes), np.float32), frame.labels).transformed(
        frame.sensor_from_canonical
    )
    ref = np.array(
        [[r["tx_m"], r["ty_m"], r["tz_m"], r["length_m"], r["width_m"], r["height_m"]] for r in rows]
    )
    np.testing.assert_allclose(back.boxes[:, :6], ref, atol=1e-4)
    for box, r in zip(
        back.boxes, rows, strict=True
    ):  # heading = first column of the quaternion's rotation matrix
        w, x, y, z = r["qw"], r["qx"], r["qy"], r["qz"]
        hx, hy = 1 - 2 * (y * y + z * z), 2 * (x * y + w * z)
        assert abs(wrap_angle(box[6] - np.arctan2(hy, hx))) < 1e-5


def test_class_mapping(frames):
    f = frames[STAMPS[0]]
    counts = {name: int((f.labels == i).sum()) for i, name in enumerate(CLASS_NAMES)}
    # 44 REGULAR_VEHICLE; BOX_TRUCK + TRUCK_CAB; 15 PEDESTRIAN; no BICYCLIST/MOTORCYCLIST in this log
    assert counts == {"car": 44, "truck": 2, "bus": 0, "pedestrian": 15, "cyclist": 0}
    assert int((f.labels == -1).sum()) == 81 - 61
    assert [av2_label(c) for c in ("ARTICULATED_BUS", "MOTORCYCLIST", "BICYCLE", "VEHICULAR_TRAILER", "x")] == [
        2, 4, -1, -1, -1,
    ]  # fmt: skip


def test_points(frames, log_dir):
    f = frames[STAMPS[1]]
    assert f.points.shape == (99466, 4) and f.points.dtype == np.float32
    raw = feather.read_table(log_dir / "sensors" / "lidar" / f"{STAMPS[1]}.feather")
    np.testing.assert_allclose(f.points[:, 3], raw.column("intensity").to_numpy() / 255.0, atol=1e-7)
    z = raw.column("z").to_numpy().astype(np.float32)
    np.testing.assert_allclose(f.points[:, 2], z + AV2_GROUND_Z_OFFSET, atol=1e-5)
    assert f.name == f"av2/{LOG}/{STAMPS[1]}"


@pytest.mark.parametrize("ts", STAMPS)
def test_ground_near_zero(frames, ground_z, ts):
    assert abs(ground_z(frames[ts].points)) < 0.3


def test_default_timestamp_is_first_sweep(log_dir, frames):
    assert av2_sweep_timestamps(log_dir) == list(STAMPS)
    np.testing.assert_array_equal(read_av2_sweep(log_dir).points, frames[STAMPS[0]].points)


def test_missing_sweep_and_log(log_dir, tmp_path):
    with pytest.raises(FileNotFoundError, match="123.feather"):
        read_av2_sweep(log_dir, 123)
    with pytest.raises(FileNotFoundError, match="sensors/lidar"):
        read_av2_sweep(tmp_path)


def test_log_without_annotations_and_bad_columns(tmp_path):
    import pyarrow as pa

    lidar = tmp_path / "sensors" / "lidar"
    lidar.mkdir(parents=True)
    table = pa.table({
        "x": pa.array(np.array([1.0, 2.0], np.float16)), "y": pa.array(np.zeros(2, np.float16)),
        "z": pa.array(np.zeros(2, np.float16)), "intensity": pa.array(np.array([0, 255], np.uint8)),
    })  # fmt: skip
    feather.write_feather(table, lidar / "5.feather")
    f = read_av2_sweep(tmp_path, ground_z_offset=0.0)
    assert f.boxes.shape == (0, 7) and f.num_points is None
    np.testing.assert_allclose(f.points, [[1, 0, 0, 0], [2, 0, 0, 1]])
    feather.write_feather(table.drop(["intensity"]), lidar / "6.feather")
    with pytest.raises(ValueError, match="intensity"):
        read_av2_sweep(tmp_path, 6)
