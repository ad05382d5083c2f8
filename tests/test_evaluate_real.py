"""fsd.evaluate's real-scan metrics: centre AP per class group, false positives, the stability block."""

from __future__ import annotations

import numpy as np
import pytest

from fsd.evaluate import evaluate_real, kept_boxes, stability
from fsd.structures import CLASS_NAMES, Detections, Frame

CAR, TRUCK, PED, CYC = (CLASS_NAMES.index(n) for n in ("car", "truck", "pedestrian", "cyclist"))


def _box(x, y, length=4.0):
    return [x, y, 0.8, length, 2.0, 1.6, 0.0]


def _frame(boxes, labels, counts, name="av1/log/1"):
    return Frame(
        points=np.zeros((10, 4), np.float32),
        boxes=np.array(boxes, np.float32).reshape(-1, 7),
        labels=np.array(labels, np.int64),
        name=name,
        num_points=np.array(counts, np.int64),
    )


def _det(boxes, scores, labels):
    return Detections(
        np.array(boxes, np.float32).reshape(-1, 7), np.array(scores, np.float32), np.array(labels)
    )


def test_perfect_detections_score_one_and_no_false_positives():
    frame = _frame([_box(10, 0), _box(20, 5), _box(5, -3, 0.6)], [CAR, TRUCK, PED], [100, 100, 30])
    det = _det([_box(10.3, 0), _box(20, 5.5), _box(5, -3.2, 0.6)], [0.9, 0.8, 0.7], [CAR, CAR, PED])
    out = evaluate_real([det], [frame])
    assert out["groups"]["vehicle"]["ap"] == pytest.approx(1.0)  # a car on a truck counts: same group
    assert out["groups"]["pedestrian"]["ap"] == pytest.approx(1.0)
    assert out["groups"]["cyclist"]["ap"] is None
    assert out["fp_per_frame"] == 0.0


def test_misses_far_boxes_and_false_positives():
    frame = _frame([_box(10, 0), _box(30, 0)], [CAR, CAR], [100, 100])
    # one hit 0.5 m off, one 1.5 m off (a miss at 1 m), one box far from every label (a false positive)
    det = _det([_box(10.5, 0), _box(31.5, 0), _box(-20, 20)], [0.9, 0.8, 0.95], [CAR, CAR, CAR])
    out = evaluate_real([det], [frame], score_thresh=0.5)
    vehicle = out["groups"]["vehicle"]
    assert vehicle["num_gt"] == 2 and vehicle["found"] == 1
    assert vehicle["ap"] == pytest.approx(0.25)  # precision 1/2 at recall 1/2
    assert out["fp_per_frame"] == 1.0  # the 1.5 m one lies within 2 m of a label: not a false positive


def test_ignored_objects_range_and_kitti_view():
    # a pedestrian with 5 points is ignored (not a miss, and a detection on it is no FP); a car 70 m out too
    frame = _frame([_box(8, 2, 0.6), _box(70, 0), _box(12, 0)], [PED, CAR, -1], [5, 500, 50])
    det = _det([_box(8, 2, 0.6), _box(70, 0), _box(12.2, 0)], [0.9, 0.9, 0.9], [PED, CAR, CAR])
    out = evaluate_real([det], [frame])
    assert out["groups"]["pedestrian"]["num_gt"] == 0
    assert out["groups"]["vehicle"]["num_gt"] == 0
    assert out["fp_per_frame"] == 0.0
    # KITTI judges only the camera's view: a lone box behind the car is not counted
    kitti = _frame([_box(10, 0)], [CAR], [100], name="kitti/000000")
    behind = _det([_box(10, 0), _box(-15, 0)], [0.9, 0.9], [CAR, CAR])
    assert evaluate_real([behind], [kitti])["fp_per_frame"] == 0.0
    assert evaluate_real([behind], [_frame([_box(10, 0)], [CAR], [100])])["fp_per_frame"] == 1.0


def test_kept_boxes_counts_confident_boxes_within_20cm():
    a = _det([_box(10, 0), _box(20, 0), _box(30, 0)], [0.9, 0.9, 0.1], [CAR] * 3)
    b = _det([_box(10.1, 0), _box(20.5, 0)], [0.9, 0.9], [CAR] * 2)
    assert kept_boxes(a, b, 0.3) == (1, 2)


def test_stability_block_tells_an_equivariant_predictor_from_a_gridded_one():
    rng = np.random.default_rng(0)
    frames = []
    for _ in range(3):
        pts = np.concatenate([rng.normal((15.3, 4.4, 1.5), 0.01, (200, 3)), np.zeros((200, 1))], axis=1)
        frames.append(Frame(pts.astype(np.float32), np.zeros((0, 7), np.float32), np.zeros(0, np.int64)))

    def follows(clouds):  # a box at the cloud's mean: moves exactly with the cloud
        return [_det([[*c[:, :3].mean(axis=0), 4, 2, 1.6, 0]], [0.9], [CAR]) for c in clouds]

    def gridded(clouds):  # a box snapped to a 2 m grid: moving the cloud by 4.8 m leaves it 1.2 m off
        return [
            _det([[*np.floor(c[:, :3].mean(axis=0) / 2) * 2 + 1, 4, 2, 1.6, 0]], [0.9], [CAR]) for c in clouds
        ]

    steady = stability(follows, frames, follows([f.points for f in frames]), 0.3)
    assert all(entry["share"] == 1.0 for entry in steady.values())
    jumpy = stability(gridded, frames, gridded([f.points for f in frames]), 0.3)
    assert jumpy["shift_4.8m"]["share"] == 0.0
    assert jumpy["shift_4.8m"]["lost"] == {"below_score": 0, "moved": 0, "vanished": 3}  # 1.2 m off
    assert jumpy["lift_1cm"]["share"] == 1.0


def test_lost_reasons_tell_a_score_drop_from_a_move_and_a_vanished_box():
    from fsd.evaluate import lost_reasons

    a = _det([_box(10, 0), _box(20, 0), _box(30, 0), _box(40, 0)], [0.9, 0.9, 0.9, 0.9], [CAR] * 4)
    b = _det([_box(10.05, 0), _box(20.1, 0), _box(30.5, 0)], [0.9, 0.2, 0.9], [CAR] * 3)
    assert lost_reasons(a, b, 0.3) == {"below_score": 1, "moved": 1, "vanished": 1}


def test_stability_takes_other_motions_and_shift_noise_spreads_them_evenly():
    """`stability(..., motions)`: the eight 4 cm shifts of benchmarks/shift_noise.py, each judged on its own. A box
    snapped to a 1 m grid in x, from a cloud 2 cm short of a cell edge, jumps a metre for the shifts with a +x
    part and stays for the others."""
    import math
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from shift_noise import directions

    motions = directions(0.04)
    assert list(motions) == ["0deg", "45deg", "90deg", "135deg", "180deg", "225deg", "270deg", "315deg"]
    assert all(math.isclose(math.hypot(dx, dy), 0.04) and dz == 0 for dx, dy, dz in motions.values())
    assert motions["90deg"][0] == pytest.approx(0.0, abs=1e-12) and motions["180deg"][0] == pytest.approx(
        -0.04
    )
    pts = np.array([[15.98, 4.4, 1.5, 0.0]], np.float32)
    frames = [Frame(pts, np.zeros((0, 7), np.float32), np.zeros(0, np.int64))]

    def snapped(clouds):
        return [_det([[math.floor(c[0, 0]) + 0.5, c[0, 1], 1.5, 4, 2, 1.6, 0]], [0.9], [CAR]) for c in clouds]

    out = stability(snapped, frames, snapped([pts]), 0.3, motions)
    assert {m: out[m]["share"] for m in motions} == {
        "0deg": 0.0, "45deg": 0.0, "90deg": 1.0, "135deg": 1.0,
        "180deg": 1.0, "225deg": 1.0, "270deg": 1.0, "315deg": 0.0,
    }  # fmt: skip
