"""read_frame format inference and options, load_split specs, plain .npy/.bin readers, ground helpers."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from fsd.data.pcd import write_pcd
from fsd.data.raw import estimate_ground_z, load_info_pickle, normalise_intensity, z_offset_transform
from fsd.data.readers import FORMATS, infer_format, load_split, read_frame
from fsd.structures import Detections, wrap_angle

NUS = "nuscenes/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"
AV2_LOG = "av2/sensor/val/7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


def test_infer_format_from_real_layouts(real_dir):
    assert infer_format(real_dir / "kitti/training/velodyne/000001.bin") == "kitti"
    assert infer_format(real_dir / AV2_LOG / "sensors/lidar/315966265259836000.feather") == "av2"
    assert infer_format(real_dir / NUS) == "nuscenes"
    assert infer_format(real_dir / "kitti_mmdet3d_000008_reduced/000008.bin") == "bin"  # not a KITTI layout


def test_infer_format_from_names(tmp_path):
    assert [infer_format(tmp_path / n) for n in ("a.pcd", "a.npy", "a.bin", "A.PCD")] == [
        "pcd",
        "npy",
        "bin",
        "pcd",
    ]
    with pytest.raises(ValueError, match="cannot tell the point format of .*a.las"):
        infer_format(tmp_path / "a.las")
    assert set(FORMATS) == {"kitti", "av2", "av1", "nuscenes", "pcd", "npy", "bin"}


def test_read_frame_dispatches_to_dataset_readers(real_dir, points_in_boxes):
    kitti = read_frame(real_dir / "kitti/training/velodyne/000001.bin")
    assert kitti.name == "kitti/000001" and points_in_boxes(kitti.points, kitti.boxes).tolist() == [71, 9, 18]
    av2 = read_frame(real_dir / AV2_LOG / "sensors/lidar/315966265360032000.feather")
    np.testing.assert_array_equal(points_in_boxes(av2.points, av2.boxes), av2.num_points)
    nus = read_frame(real_dir / NUS)
    assert len(nus.points) == 34688 and len(nus.boxes) == 0
    nus = read_frame(real_dir / NUS, info_pkl=real_dir / "nuscenes/n015-2018-07-24-11-22-45+0800.pkl")
    assert len(nus.boxes) == 69
    d8 = real_dir / "kitti_mmdet3d_000008_reduced"
    k8 = read_frame(d8 / "000008.bin", format="kitti", info_pkl=d8 / "000008.pkl")
    np.testing.assert_array_equal(points_in_boxes(k8.points, k8.boxes), k8.num_points)
    raw8 = read_frame(d8 / "000008.bin")  # plain .bin: points only, file z kept
    assert len(raw8.boxes) == 0 and np.allclose(raw8.canonical_from_sensor, np.eye(4))


def test_ground_z_offset_override(real_dir, ground_z):
    path = real_dir / "kitti/training/velodyne/000003.bin"
    base = read_frame(path)
    lifted = read_frame(path, ground_z_offset=2.0)
    np.testing.assert_allclose(lifted.points[:, 2], base.points[:, 2] + 0.27, atol=1e-5)
    np.testing.assert_allclose(lifted.boxes[:, 2], base.boxes[:, 2] + 0.27, atol=1e-5)
    auto = read_frame(real_dir / "kitti_mmdet3d_000008_reduced/000008.bin", ground_z_offset="auto")
    assert abs(ground_z(auto.points)) < 0.15
    with pytest.raises(ValueError, match="'auto'"):
        read_frame(path, ground_z_offset="high")


def test_detections_round_trip_every_dataset(real_dir):
    """Canonical boxes -> Detections -> file frame -> canonical again is the identity, for every reader."""
    frames = [
        read_frame(real_dir / "kitti/training/velodyne/000001.bin"),
        read_frame(real_dir / AV2_LOG / "sensors/lidar/315966265259836000.feather"),
        read_frame(real_dir / NUS, info_pkl=real_dir / "nuscenes/n015-2018-07-24-11-22-45+0800.pkl"),
    ]
    for f in frames:
        det = Detections(f.boxes, np.linspace(0, 1, len(f.boxes), dtype=np.float32), np.maximum(f.labels, 0))
        in_file = det.transformed(f.sensor_from_canonical)
        again = in_file.transformed(f.canonical_from_sensor)
        np.testing.assert_allclose(again.boxes[:, :6], f.boxes[:, :6], atol=1e-4)
        assert np.abs(wrap_angle(again.boxes[:, 6] - f.boxes[:, 6])).max() < 1e-5
        np.testing.assert_allclose(f.sensor_from_canonical @ f.canonical_from_sensor, np.eye(4), atol=1e-12)


def test_load_split_kitti_and_av2(real_dir):
    kitti = load_split(f"kitti:{real_dir / 'kitti'}")
    assert [f.name for f in kitti] == ["kitti/000000", "kitti/000001", "kitti/000002", "kitti/000003"]
    assert [len(f.boxes) for f in kitti] == [1, 3, 2, 1]
    assert len(load_split(f"kitti:{real_dir / 'kitti/training'}")) == 4
    av2 = load_split(f"av2:{real_dir / 'av2'}")
    assert [len(f.boxes) for f in av2] == [81, 81]
    assert len(load_split(f"av2:{real_dir / AV2_LOG}")) == 2
    nus = load_split(f"nuscenes:{real_dir / 'nuscenes/n015-2018-07-24-11-22-45+0800.pkl'}")
    assert len(nus) == 1 and len(nus[0].boxes) == 69


def test_load_split_errors(tmp_path):
    with pytest.raises(ValueError, match="KIND:PATH"):
        load_split("waymo:/x")
    with pytest.raises(ValueError, match="KIND:PATH"):
        load_split(str(tmp_path))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_split(f"kitti:{tmp_path / 'nope'}")
    with pytest.raises(FileNotFoundError, match="no velodyne"):
        load_split(f"kitti:{tmp_path}")
    (tmp_path / "velodyne").mkdir()
    with pytest.raises(ValueError, match="holds no .bin"):
        load_split(f"kitti:{tmp_path}")
    with pytest.raises(ValueError, match="no AV2 log"):
        load_split(f"av2:{tmp_path}")


def test_read_frame_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.bin"):
        read_frame(tmp_path / "missing.bin")
    p = tmp_path / "a.bin"
    np.zeros(6, np.float32).tofile(p)
    with pytest.raises(ValueError, match="unknown point format 'las'"):
        read_frame(p, format="las")
    with pytest.raises(ValueError, match="a.bin: 6 float32 values do not split into rows of 4"):
        read_frame(p)
    with pytest.raises(ValueError, match="option not understood by the bin reader"):
        read_frame(p, info_pkl="x", num_columns=3)
    with pytest.raises(ValueError, match="needs info_pkl"):
        read_frame(p, format="kitti")


def test_npy_and_bin_readers(tmp_path):
    pts = np.array([[1, 2, 3, 128], [4, 5, 6, 255], [7, 8, 9, 0]], dtype=np.float32)
    np.save(tmp_path / "a.npy", pts)
    f = read_frame(tmp_path / "a.npy")
    np.testing.assert_allclose(f.points[:, 3], [128 / 255, 1, 0], rtol=1e-6)  # auto scale: 8-bit
    np.save(tmp_path / "b.npy", pts[:, :3].astype(np.float64))
    f = read_frame(tmp_path / "b.npy", ground_z_offset=1.0)
    np.testing.assert_allclose(f.points, [[1, 2, 4, 0], [4, 5, 7, 0], [7, 8, 10, 0]])
    np.save(tmp_path / "c.npy", pts[:, :2])
    with pytest.raises(ValueError, match="c.npy: expected an array"):
        read_frame(tmp_path / "c.npy")
    # 5-column float32 .bin with intensity in column 4
    five = np.concatenate([pts[:, :3], np.zeros((3, 1), np.float32), pts[:, 3:] / 255], axis=1)
    five.tofile(tmp_path / "d.bin")
    f = read_frame(tmp_path / "d.bin", num_columns=5, columns=(0, 1, 2, 4))
    np.testing.assert_allclose(f.points[:, 3], pts[:, 3] / 255, rtol=1e-6)
    f = read_frame(tmp_path / "d.bin", num_columns=5, columns=(0, 1, 2, None))
    assert (f.points[:, 3] == 0).all()
    np.zeros((0, 4), np.float32).tofile(tmp_path / "e.bin")
    empty = read_frame(tmp_path / "e.bin")
    assert empty.points.shape == (0, 4) and empty.boxes.shape == (0, 7)


def test_pcd_through_read_frame(tmp_path):
    pts = np.array([[1, 0, 0, 0.5], [2, 0, 0, 1.0]], np.float32)
    write_pcd(tmp_path / "a.pcd", pts, ["x", "y", "z", "intensity"], binary=False)
    f = read_frame(tmp_path / "a.pcd", ground_z_offset=1.0)
    np.testing.assert_allclose(f.points, [[1, 0, 1, 0.5], [2, 0, 1, 1.0]])


def test_estimate_ground_z_on_synthetic_scene():
    rng = np.random.default_rng(0)
    ground = np.column_stack([rng.uniform(-40, 40, (20000, 2)), rng.normal(-1.6, 0.02, 20000)])
    walls = np.column_stack([rng.uniform(-40, 40, (5000, 2)), rng.uniform(-1.6, 3.0, 5000)])
    below = np.column_stack([rng.uniform(-40, 40, (20, 2)), rng.uniform(-5, -3, 20)])  # multipath noise
    assert abs(estimate_ground_z(np.concatenate([ground, walls, below])) + 1.6) < 0.02
    with pytest.raises(ValueError, match="only 0 points"):
        estimate_ground_z(np.zeros((10, 3)))


def test_helpers():
    np.testing.assert_array_equal(
        z_offset_transform(1.5, -np.pi / 2)[:3, :3], [[0, 1, 0], [-1, 0, 0], [0, 0, 1]]
    )
    t = z_offset_transform(0.0, 0.3)
    np.testing.assert_allclose(t[:2, :2], [[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]])
    np.testing.assert_allclose(normalise_intensity(np.array([0.0, 0.5, 1.0])), [0, 0.5, 1])
    np.testing.assert_allclose(
        normalise_intensity(np.array([0, 1000, np.nan])), [0, 1000 / 65535, 0]
    )  # 16-bit
    np.testing.assert_allclose(normalise_intensity(np.array([0, 70000.0])), [0, 1])  # wider: own max
    np.testing.assert_allclose(normalise_intensity(np.array([0, 10]), 20.0), [0, 0.5])
    assert normalise_intensity(np.zeros(0)).shape == (0,)


def test_info_pickle_refuses_code(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"data_list": [Evil()]}))
    with pytest.raises(ValueError, match="evil.pkl.*builtins.print"):
        load_info_pickle(path)
    path.write_bytes(pickle.dumps({"a": np.arange(3), "b": np.float32(2.0)}, protocol=2))
    assert load_info_pickle(path)["a"].tolist() == [0, 1, 2]
