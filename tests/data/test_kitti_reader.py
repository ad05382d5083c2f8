"""KITTI reader against the real fixture: box conversion, stored point counts, ground, frame round trip."""

from __future__ import annotations

import numpy as np
import pytest

from fsd.data.kitti import camera_boxes_to_lidar, read_kitti, read_kitti_calib, read_kitti_mmdet3d
from fsd.data.raw import load_info_pickle
from fsd.structures import CLASS_NAMES, Detections, wrap_angle

FRAMES = ("000000", "000001", "000002", "000003")


@pytest.fixture(scope="module")
def kitti(real_dir):
    root = real_dir / "kitti"
    infos = {e["point_cloud"]["lidar_idx"]: e for e in load_info_pickle(root / "kitti_infos_train.pkl")}
    frames = {i: read_kitti(root / "training", i) for i in FRAMES}
    return root, infos, frames


@pytest.mark.parametrize("frame_id", FRAMES)
def test_counts_match_openpcdet_num_points_in_gt(kitti, points_in_boxes, frame_id):
    _, infos, frames = kitti
    frame = frames[frame_id]
    annos = infos[frame_id]["annos"]
    stored = np.asarray(annos["num_points_in_gt"])[np.asarray(annos["name"]) != "DontCare"]
    assert len(frame.boxes) == len(stored) > 0
    np.testing.assert_array_equal(points_in_boxes(frame.points, frame.boxes), stored)


@pytest.mark.parametrize("frame_id", FRAMES)
def test_boxes_match_gt_boxes_lidar(kitti, frame_id):
    _, infos, frames = kitti
    frame = frames[frame_id]
    annos = infos[frame_id]["annos"]
    ref = np.asarray(annos["gt_boxes_lidar"], dtype=np.float64)  # OpenPCDet keeps no DontCare rows here
    assert ref.shape == frame.boxes.shape
    back = Detections(frame.boxes, np.ones(len(frame.boxes), np.float32), frame.labels).transformed(
        frame.sensor_from_canonical
    )
    np.testing.assert_allclose(back.boxes[:, :6], ref[:, :6], atol=1e-4)
    assert np.abs(wrap_angle(back.boxes[:, 6] - ref[:, 6])).max() < 1e-4


def test_labels_and_names(kitti):
    _, _, frames = kitti
    names = {i: [CLASS_NAMES[j] if j >= 0 else "-" for j in f.labels] for i, f in frames.items()}
    assert names == {
        "000000": ["pedestrian"],
        "000001": ["truck", "car", "cyclist"],
        "000002": ["-", "car"],  # Misc -> -1
        "000003": ["car"],
    }
    assert all(f.labels.dtype == np.int64 and f.num_points is None for f in frames.values())
    assert frames["000001"].name == "kitti/000001"


def test_points_intensity_and_dtype(kitti):
    _, _, frames = kitti
    f = frames["000002"]
    assert f.points.dtype == np.float32 and f.points.shape == (126891, 4)
    assert f.boxes.dtype == np.float32 and f.boxes.shape == (2, 7)
    assert 0.0 <= f.points[:, 3].min() and f.points[:, 3].max() <= 1.0
    assert f.canonical_from_sensor.dtype == np.float64 and f.canonical_from_sensor.shape == (4, 4)


@pytest.mark.parametrize("frame_id", FRAMES)
def test_ground_near_zero(kitti, ground_z, frame_id):
    assert abs(ground_z(kitti[2][frame_id].points)) < 0.3


def test_num_points_from_info_pkl(kitti):
    root, infos, _ = kitti
    frame = read_kitti(root / "training", "000001", info_pkl=root / "kitti_infos_train.pkl")
    np.testing.assert_array_equal(frame.num_points, [71, 9, 18])


def test_ground_offset_override(kitti):
    root, _, frames = kitti
    moved = read_kitti(root / "training", "000000", ground_z_offset=0.0)
    np.testing.assert_allclose(moved.points[:, 2] + 1.73, frames["000000"].points[:, 2], atol=1e-5)
    np.testing.assert_allclose(moved.canonical_from_sensor, np.eye(4))


def test_mmdet3d_info_000008(real_dir, points_in_boxes, ground_z):
    d = real_dir / "kitti_mmdet3d_000008_reduced"
    frame = read_kitti_mmdet3d(d / "000008.bin", d / "000008.pkl")
    assert len(frame.points) == 17238
    np.testing.assert_array_equal(frame.num_points, [1325, 1900, 881, 659, 55, 162])
    np.testing.assert_array_equal(points_in_boxes(frame.points, frame.boxes), frame.num_points)
    assert (frame.labels == CLASS_NAMES.index("car")).all()


def test_conversion_formula_on_synthetic_calib():
    """A camera box (axis swap only) converts to the expected LiDAR gravity-centre box."""
    velo_to_cam = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=np.float64)
    # camera (x right, y down, z forward): bottom centre 10 m ahead, 1 m right, 1.5 m below the camera
    cam = np.array([[1.0, 1.5, 10.0, 4.0, 1.6, 1.8, 0.0]])  # x, y, z, l, h, w, ry
    out = camera_boxes_to_lidar(cam, velo_to_cam)
    np.testing.assert_allclose(out, [[10.0, -1.0, -1.5 + 0.8, 4.0, 1.8, 1.6, -np.pi / 2]], atol=1e-12)
    assert camera_boxes_to_lidar(np.zeros((0, 7)), velo_to_cam).shape == (0, 7)


def _write_layout(root, label_text, with_calib=True):
    for sub in ("velodyne", "label_2", "calib"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    pts = np.array([[10.0, -1.0, -0.7, 0.5], [30.0, 0.0, 0.0, 0.2]], dtype=np.float32)
    pts.tofile(root / "velodyne" / "000007.bin")
    if label_text is not None:
        (root / "label_2" / "000007.txt").write_text(label_text)
    if with_calib:
        ident = " ".join(["1", "0", "0", "0", "1", "0", "0", "0", "1"])
        tr = "0 -1 0 0 0 0 -1 0 1 0 0 0"
        (root / "calib" / "000007.txt").write_text(
            f"P2: {' '.join(['0'] * 12)}\nR0_rect: {ident}\nTr_velo_to_cam: {tr}\n"
        )


def test_synthetic_layout_classes_and_dontcare(tmp_path, points_in_boxes):
    label = (
        "Van 0 0 0 0 0 10 10 1.6 1.8 4.0 1.0 1.5 10.0 0.0\n"
        "DontCare -1 -1 -10 0 0 10 10 -1 -1 -1 -1000 -1000 -1000 -10\n"
        "Person_sitting 0 0 0 0 0 10 10 1.0 0.5 0.5 0.0 1.0 30.0 0.0\n"
        "Tram 0 0 0 0 0 10 10 3.0 2.5 15.0 5.0 1.5 50.0 0.0\n"
    )
    _write_layout(tmp_path, label)
    f = read_kitti(tmp_path, "000007", ground_z_offset=0.0)
    assert f.labels.tolist() == [0, 3, -1]
    assert points_in_boxes(f.points, f.boxes).tolist() == [1, 1, 0]


def test_testing_split_without_labels(tmp_path):
    _write_layout(tmp_path, None, with_calib=False)
    f = read_kitti(tmp_path, "000007")
    assert f.boxes.shape == (0, 7) and f.labels.shape == (0,) and len(f.points) == 2


def test_errors_name_the_file(tmp_path):
    _write_layout(tmp_path, "Car 0 0 0 0 0 10 10 1.6 1.8\n")
    with pytest.raises(ValueError, match="000007.txt:1"):
        read_kitti(tmp_path, "000007")
    with pytest.raises(FileNotFoundError, match="velodyne/000999.bin"):
        read_kitti(tmp_path, "000999")
    (tmp_path / "calib" / "000007.txt").write_text("P2: 1 2 3\n")
    with pytest.raises(ValueError, match="R0_rect"):
        read_kitti_calib(tmp_path / "calib" / "000007.txt")
