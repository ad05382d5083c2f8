"""Argoverse 1 reader: PLY parsing on a written file, and the real fixture log (classes, counts, ground, split)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fsd.data.av1 import (
    AV1_GROUND_Z_OFFSET,
    av1_label,
    av1_sweep_timestamps,
    read_av1_sweep,
    read_ply_points,
)
from fsd.data.readers import av1_split_timestamps, infer_format, load_split, read_frame
from fsd.structures import CLASS_NAMES

LOG = "c6911883-1843-3727-8eaa-41dc8cda8993"


def _write_log(tmp_path, ts=1000, boxes=()):
    log = tmp_path / "log"
    (log / "lidar").mkdir(parents=True)
    (log / "per_sweep_annotations_amodal").mkdir()
    rng = np.random.default_rng(0)
    n = 500
    rec = np.zeros(
        n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "u1"), ("laser_number", "<u2")]
    )
    rec["x"], rec["y"] = rng.uniform(-20, 20, n), rng.uniform(-20, 20, n)
    rec["z"], rec["intensity"] = rng.uniform(-0.3, 2.0, n), rng.integers(0, 256, n)
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by a test\nelement vertex 500\n"
        "property float x\nproperty float y\nproperty float z\nproperty uchar intensity\n"
        "property ushort laser_number\nend_header\n"
    )
    (log / "lidar" / f"PC_{ts}.ply").write_bytes(header.encode() + rec.tobytes())
    labels = [
        {
            "center": {"x": x, "y": y, "z": z},
            "rotation": {"x": 0.0, "y": 0.0, "z": float(np.sin(yaw / 2)), "w": float(np.cos(yaw / 2))},
            "length": 4.0,
            "width": 2.0,
            "height": 1.6,
            "label_class": cls,
            "track_label_uuid": "u",
            "timestamp": ts,
        }  # fmt: skip
        for x, y, z, yaw, cls in boxes
    ]
    (log / "per_sweep_annotations_amodal" / f"tracked_object_labels_{ts}.json").write_text(json.dumps(labels))
    return log, rec


def test_ply_reader_reads_every_property(tmp_path):
    log, rec = _write_log(tmp_path)
    cols = read_ply_points(log / "lidar" / "PC_1000.ply")
    assert sorted(cols) == ["intensity", "laser_number", "x", "y", "z"]
    np.testing.assert_array_equal(cols["x"], rec["x"])
    np.testing.assert_array_equal(cols["intensity"], rec["intensity"])


def test_ply_reader_refuses_what_it_cannot_read(tmp_path):
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"not a ply\n")
    with pytest.raises(ValueError, match="not a PLY"):
        read_ply_points(bad)
    big = tmp_path / "big.ply"
    big.write_bytes(
        b"ply\nformat binary_big_endian 1.0\nelement vertex 1\nproperty float x\nend_header\n\0\0\0\0"
    )
    with pytest.raises(ValueError, match="not supported"):
        read_ply_points(big)


def test_sweep_frame_labels_counts_and_lift(tmp_path, points_in_boxes):
    boxes = [(5.0, 3.0, 0.5, 0.7, "VEHICLE"), (-8.0, 2.0, 0.6, 0.0, "ON_ROAD_OBSTACLE")]
    log, rec = _write_log(tmp_path, boxes=boxes)
    frame = read_av1_sweep(log)
    assert frame.name == "av1/log/1000"
    assert frame.labels.tolist() == [CLASS_NAMES.index("car"), -1]
    np.testing.assert_allclose(frame.boxes[0, 6], 0.7, atol=1e-6)
    # z lifted by the ground offset, points and boxes alike; intensity scaled to [0, 1]
    np.testing.assert_allclose(frame.points[:, 2], rec["z"] + AV1_GROUND_Z_OFFSET, atol=1e-5)
    np.testing.assert_allclose(
        frame.boxes[:, 2], [0.5 + AV1_GROUND_Z_OFFSET, 0.6 + AV1_GROUND_Z_OFFSET], atol=1e-5
    )
    assert frame.points[:, 3].max() <= 1.0
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=1)
    raw = np.array([b[:3] + (4.0, 2.0, 1.6, b[3]) for b in boxes])
    np.testing.assert_array_equal(frame.num_points, points_in_boxes(xyz, raw))
    assert infer_format(log / "lidar" / "PC_1000.ply") == "av1"
    assert read_frame(log / "lidar" / "PC_1000.ply").name == frame.name


def test_av1_labels_map_onto_detector_classes():
    assert CLASS_NAMES[av1_label("VEHICLE")] == "car"
    assert CLASS_NAMES[av1_label("LARGE_VEHICLE")] == "truck"
    assert CLASS_NAMES[av1_label("BUS")] == "bus"
    assert CLASS_NAMES[av1_label("PEDESTRIAN")] == "pedestrian"
    assert CLASS_NAMES[av1_label("BICYCLIST")] == "cyclist"
    for other in ("TRAILER", "ON_ROAD_OBSTACLE", "OTHER_MOVER", "BICYCLE", "MOTORCYCLE"):
        assert av1_label(other) == -1


@pytest.fixture(scope="module")
def log_dir(real_dir):
    return real_dir / "argoverse1" / LOG


def test_real_log_splits_by_time(log_dir):
    stamps = av1_sweep_timestamps(log_dir)
    train, val = av1_split_timestamps(log_dir, "train"), av1_split_timestamps(log_dir, "val")
    assert (len(stamps), len(train), len(val)) == (79, 52, 27)
    assert train + val == stamps and max(train) < min(val)
    frames = load_split(f"av1-val:{log_dir.parent}")
    assert [f.name for f in frames] == [f"av1/{LOG}/{ts}" for ts in val]


def test_real_sweep_boxes_hold_their_points_and_sit_on_the_ground(log_dir, points_in_boxes):
    frame = read_av1_sweep(log_dir, av1_sweep_timestamps(log_dir)[0])
    assert len(frame.points) > 80_000
    np.testing.assert_array_equal(frame.num_points, points_in_boxes(frame.points, frame.boxes))
    near_cars = (frame.labels == CLASS_NAMES.index("car")) & (frame.num_points > 50)
    near_cars &= np.hypot(frame.boxes[:, 0], frame.boxes[:, 1]) < 20
    bottoms = frame.boxes[near_cars, 2] - frame.boxes[near_cars, 5] / 2
    assert near_cars.sum() >= 5
    assert abs(float(np.median(bottoms))) < 0.1  # canonical: ground at z = 0
