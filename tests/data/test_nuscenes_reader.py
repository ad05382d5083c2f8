"""nuScenes reader against the real LIDAR_TOP fixture: axis turn, gravity-centre boxes, counts, ground."""

from __future__ import annotations

import numpy as np
import pytest

from fsd.data.nuscenes import read_nuscenes
from fsd.data.raw import load_info_pickle
from fsd.structures import CLASS_NAMES, Detections, wrap_angle

SWEEP = "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"
INFO = "n015-2018-07-24-11-22-45+0800.pkl"


@pytest.fixture(scope="module")
def paths(real_dir):
    return real_dir / "nuscenes" / SWEEP, real_dir / "nuscenes" / INFO


@pytest.fixture(scope="module")
def frame(paths):
    return read_nuscenes(*paths)


@pytest.fixture(scope="module")
def entry(paths):
    return load_info_pickle(paths[1])["data_list"][0]


def test_counts_match_num_lidar_pts_per_readme(frame, entry, points_in_boxes):
    """README: the count equals num_lidar_pts for 61/69 boxes, the rest differ by 1-16 boundary points."""
    stored = np.array([i["num_lidar_pts"] for i in entry["instances"]])
    np.testing.assert_array_equal(frame.num_points, stored)
    diff = points_in_boxes(frame.points, frame.boxes) - stored
    assert len(diff) == 69
    assert int((diff == 0).sum()) >= 61
    assert int(np.abs(diff).max()) <= 16


def test_boxes_round_trip_to_lidar_top(frame, entry):
    ref = np.array([i["bbox_3d"] for i in entry["instances"]], dtype=np.float64)
    back = Detections(frame.boxes, np.zeros(len(frame.boxes), np.float32), frame.labels).transformed(
        frame.sensor_from_canonical
    )
    np.testing.assert_allclose(back.boxes[:, :6], ref[:, :6], atol=1e-4)
    assert np.abs(wrap_angle(back.boxes[:, 6] - ref[:, 6])).max() < 1e-5


def test_canonical_x_is_forward(frame, entry):
    """The canonical turn agrees with the rotation of the info's lidar2ego (ego x = forward) within 2 deg."""
    lidar2ego = np.array(entry["lidar_points"]["lidar2ego"])
    rot = frame.canonical_from_sensor[:3, :3]
    for axis in np.eye(3):
        cos = np.dot(rot @ axis, lidar2ego[:3, :3] @ axis)
        assert cos > np.cos(np.radians(2.0))


def test_class_mapping(frame):
    counts = {name: int((frame.labels == i).sum()) for i, name in enumerate(CLASS_NAMES)}
    # truck 2 + construction_vehicle 1; bicycle 1 -> cyclist; barrier/cone/unlabelled -> -1
    assert counts == {"car": 8, "truck": 3, "bus": 1, "pedestrian": 30, "cyclist": 1}
    assert int((frame.labels == -1).sum()) == 22 + 3 + 1


def test_points_only_without_info(paths):
    f = read_nuscenes(paths[0])
    assert f.points.shape == (34688, 4) and f.points.dtype == np.float32
    assert f.boxes.shape == (0, 7) and f.num_points is None
    assert 0.0 <= f.points[:, 3].min() and f.points[:, 3].max() <= 1.0
    raw = np.fromfile(paths[0], dtype=np.float32).reshape(-1, 5)
    np.testing.assert_array_equal(f.points[:, 0], raw[:, 1])  # forward
    np.testing.assert_array_equal(f.points[:, 1], -raw[:, 0])  # left
    np.testing.assert_allclose(f.points[:, 3], raw[:, 3] / 255.0, atol=1e-7)


def test_ground_near_zero(frame, ground_z):
    assert abs(ground_z(frame.points)) < 0.3


def test_bad_file_sizes(tmp_path):
    bad = tmp_path / "x.pcd.bin"
    np.zeros(7, np.float32).tofile(bad)
    with pytest.raises(ValueError, match="x.pcd.bin.*multiple of 5"):
        read_nuscenes(bad)
    with pytest.raises(FileNotFoundError, match="nope.pcd.bin"):
        read_nuscenes(tmp_path / "nope.pcd.bin")
