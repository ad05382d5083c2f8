"""Detection evaluation: hand-computed AP, ignore rules, and a cross-check against av2 when installed."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fsd.evaluate import av2_ap, evaluate, format_table, voc_ap
from fsd.structures import CLASS_NAMES, Detections, Frame

CAR, TRUCK, BUS, PED = 0, 1, 2, 3


def _frame(boxes, labels, num_points=None) -> Frame:
    boxes = np.asarray(boxes, np.float32).reshape(-1, 7)
    return Frame(
        points=np.zeros((0, 4), np.float32),
        boxes=boxes,
        labels=np.asarray(labels, np.int64),
        num_points=None if num_points is None else np.asarray(num_points, np.int64),
    )


def _dets(boxes, scores, labels) -> Detections:
    return Detections(
        np.asarray(boxes, np.float32).reshape(-1, 7),
        np.asarray(scores, np.float32),
        np.asarray(labels, np.int64),
    )


def _car(x, y=0.0, length=4.5, yaw=0.0):
    return [x, y, 0.8, length, 1.9, 1.6, yaw]


def test_perfect_predictions_give_one_and_json_safe():
    frames = [
        _frame([_car(10), _car(20, 5, yaw=0.7), [5, 5, 0.9, 0.8, 0.7, 1.8, 0.0]], [CAR, CAR, PED]),
        _frame([_car(-10, 3, length=10.0)], [BUS]),
    ]
    preds = [_dets(f.boxes, np.linspace(0.9, 0.5, len(f.boxes)), f.labels) for f in frames]
    res = evaluate(preds, frames)
    assert res["num_frames"] == 2
    for name in ("car", "pedestrian", "bus"):
        entry = res["classes"][name]
        assert entry["ap_3d"] == {"0.25": 1.0, "0.5": 1.0, "0.7": 1.0}
        assert entry["ap_bev"] == {"0.25": 1.0, "0.5": 1.0, "0.7": 1.0}
        assert entry["ap_center"] == pytest.approx(1.0)
    assert res["classes"]["car"]["num_gt"] == 2
    assert res["classes"]["truck"]["ap_3d"]["0.5"] is None and res["classes"]["truck"]["num_gt"] == 0
    assert res["classes"]["truck"]["ap_center"] is None
    assert res["length_breakdown"]["[0,4)"] is None  # no vehicle shorter than 4 m
    assert res["length_breakdown"]["[4,8)"] == 1.0 and res["length_breakdown"]["[8,12)"] == 1.0
    json.dumps(res)  # no NaN
    table = format_table(res)
    assert "| car | 2 | 100.00" in table and "[12,inf)" in table


def test_shift_below_threshold_gives_zero():
    frames = [_frame([_car(10)], [CAR])]
    # 1.5 m shift of a 4.5 m box: IoU = 3/6 = 0.5 -> AP 1 at 0.25 and 0.5, 0 at 0.7 (3D and BEV).
    res = evaluate([_dets([_car(11.5)], [0.9], [CAR])], frames)
    assert res["classes"]["car"]["ap_3d"] == {"0.25": 1.0, "0.5": 1.0, "0.7": 0.0}
    res = evaluate([_dets([_car(13.0)], [0.9], [CAR])], frames)  # IoU 1.5/7.5 = 0.2
    assert res["classes"]["car"]["ap_bev"] == {"0.25": 0.0, "0.5": 0.0, "0.7": 0.0}
    # Centre distance 3 m: TP only at the 4 m threshold -> mean of (0, 0, 0, 1).
    assert res["classes"]["car"]["ap_center"] == pytest.approx(0.25)


def test_hand_computed_pr_curve():
    gt = [_car(0), _car(20), _car(40)]
    dets = [_car(0), _car(60), _car(20), _car(80)]
    res = evaluate([_dets(dets, [0.9, 0.8, 0.7, 0.6], [CAR] * 4)], [_frame(gt, [CAR] * 3)])
    # TP FP TP FP over 3 GT: recall 1/3, 1/3, 2/3, 2/3; precision 1, 1/2, 2/3, 1/2 -> AP = 1/3 + 2/9.
    assert res["classes"]["car"]["ap_3d"]["0.7"] == pytest.approx(5 / 9)
    assert voc_ap(np.array([True, False, True, False]), 3) == pytest.approx(5 / 9)
    assert math.isnan(voc_ap(np.array([True]), 0)) and voc_ap(np.zeros(0, bool), 2) == 0.0
    # AV2: 101 recall samples of the envelope; recall 0..1/3 -> 1, (1/3, 2/3] -> 2/3, above -> 0.
    expected = (34 * 1.0 + 33 * (2 / 3)) / 101
    assert av2_ap(np.array([True, False, True, False]), 3) == pytest.approx(expected, abs=1e-6)


def test_duplicate_detection_is_fp_and_ignored_gt():
    frames = [_frame([_car(0), _car(20)], [CAR, -1])]
    dets = [_car(0), _car(0.1), _car(20)]  # duplicate on GT 0, one on an ignored GT
    res = evaluate([_dets(dets, [0.9, 0.8, 0.95], [CAR] * 3)], frames)
    # Det on the ignored GT is dropped; TP then FP over 1 GT -> AP 1.
    assert res["classes"]["car"]["ap_3d"]["0.5"] == 1.0
    assert res["classes"]["car"]["num_gt"] == 1
    dets = [_car(0.1), _car(0)]
    res = evaluate([_dets(dets, [0.9, 0.8], [CAR, CAR])], [_frame([_car(0)], [CAR])])
    assert res["classes"]["car"]["ap_3d"]["0.7"] == 1.0  # FP comes after the only TP


def test_other_class_does_not_match():
    res = evaluate([_dets([_car(0)], [0.9], [TRUCK])], [_frame([_car(0)], [CAR])])
    assert res["classes"]["car"]["ap_3d"]["0.5"] == 0.0
    assert res["classes"]["truck"]["ap_3d"]["0.5"] is None


def test_length_breakdown_ignore_rules():
    gt = [_car(0, length=4.5), _car(30, length=10.0), _car(60, length=10.0)]
    labels = [CAR, BUS, TRUCK]
    # Class-agnostic: a "car" detection on the 10 m bus still matches among vehicles.
    dets = [_car(0, length=4.5), _car(30, length=10.0), _car(90, length=10.0), _car(120, length=4.2)]
    res = evaluate([_dets(dets, [0.5, 0.9, 0.8, 0.7], [CAR, CAR, TRUCK, CAR])], [_frame(gt, labels)])
    bd = res["length_breakdown"]
    # [4,8): GT = car only. The detection on the bus is matched to an ignored GT (dropped); the 10 m FP is
    # outside the bin (dropped); the 4.2 m FP at x=120 counts. Order: FP(0.7), TP(0.5) -> AP 0.5.
    assert bd["[4,8)"] == pytest.approx(0.5)
    # [8,12): GT = bus, truck. TP(0.9), FP(0.8, 10 m), 4.2 m FP ignored, car det matches ignored GT.
    # recall 1/2 at precision 1, never reaches the truck -> AP 0.5.
    assert bd["[8,12)"] == pytest.approx(0.5)
    assert bd["[0,4)"] is None and bd["[12,inf)"] is None
    # The per-class AP is label-aware: the "car" detection on the bus is an FP for car.
    assert res["classes"]["bus"]["ap_3d"]["0.5"] == 0.0


def test_center_ap_av2_rules():
    # Far false positive steals the GT (av2's assignment has no distance gate).
    gt = _frame([_car(10)], [CAR])
    res = evaluate([_dets([_car(60), _car(10.3)], [0.95, 0.9], [CAR, CAR])], [gt])
    assert res["classes"]["car"]["ap_center"] == 0.0
    # GT without points is not evaluated; a GT beyond 150 m is not either.
    frames = [_frame([_car(10), _car(30), _car(200)], [CAR, CAR, CAR], num_points=[5, 0, 5])]
    res = evaluate([_dets([_car(10)], [0.9], [CAR])], frames)
    assert res["classes"]["car"]["ap_center"] == pytest.approx(1.0)


def test_empty_inputs():
    res = evaluate([Detections.empty()], [_frame(np.zeros((0, 7)), [])])
    assert all(v["ap_3d"]["0.5"] is None for v in res["classes"].values())
    res = evaluate([Detections.empty()], [_frame([_car(0)], [CAR])])
    assert res["classes"]["car"]["ap_3d"]["0.5"] == 0.0 and res["classes"]["car"]["ap_center"] == 0.0
    assert evaluate([], [])["num_frames"] == 0
    with pytest.raises(ValueError):
        evaluate([Detections.empty()], [])


def _random_scene(rng, num_frames: int):
    frames, preds = [], []
    dims = {CAR: (4.5, 1.9, 1.6), BUS: (11.0, 2.8, 3.2), PED: (0.8, 0.7, 1.8)}
    for _ in range(num_frames):
        boxes, labels, pts = [], [], []
        for c in (CAR, BUS, PED):
            for _ in range(int(rng.integers(0, 6))):
                length, width, height = dims[c]
                yaw = rng.uniform(-np.pi, np.pi)
                boxes.append([*rng.uniform(-70, 70, 2), height / 2, length, width, height, yaw])
                labels.append(c)
                pts.append(int(rng.integers(0, 4)))  # some GT without points
        boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
        frames.append(_frame(boxes, labels, pts))
        d_boxes, d_scores, d_labels = [], [], []
        for b, c in zip(boxes, labels, strict=True):
            if rng.random() < 0.8:
                jitter = rng.normal(0, rng.choice([0.2, 0.8, 2.0]), 3)
                d_boxes.append([*(b[:3] + jitter), *b[3:]])
                d_scores.append(rng.random())
                d_labels.append(c)
        for _ in range(int(rng.integers(0, 5))):
            c = int(rng.choice([CAR, BUS, PED]))
            d_boxes.append([*rng.uniform(-80, 80, 2), 1.0, *dims[c], 0.0])
            d_scores.append(rng.random())
            d_labels.append(c)
        preds.append(_dets(np.asarray(d_boxes).reshape(-1, 7), d_scores, d_labels))
    return preds, frames


def _to_av2(preds, frames):
    import pandas as pd

    names = {CAR: "REGULAR_VEHICLE", BUS: "BUS", PED: "PEDESTRIAN"}

    def rows(boxes, labels, ts, extra_name, extra):
        out = []
        for b, c, e in zip(boxes, labels, extra, strict=True):
            x, y, z, length, width, height, yaw = (float(v) for v in b)
            out.append(
                dict(log_id="log", timestamp_ns=ts, category=names[int(c)], tx_m=x, ty_m=y, tz_m=z,
                     length_m=length, width_m=width, height_m=height, qw=math.cos(yaw / 2), qx=0.0, qy=0.0,
                     qz=math.sin(yaw / 2), **{extra_name: e})
            )  # fmt: skip
        return out

    dts, gts = [], []
    for ts, (p, f) in enumerate(zip(preds, frames, strict=True)):
        dts += rows(p.boxes, p.labels, ts, "score", p.scores.astype(float))
        gts += rows(f.boxes, f.labels, ts, "num_interior_pts", f.num_points)
    return pd.DataFrame(dts), pd.DataFrame(gts), names


def test_center_ap_matches_av2():
    pytest.importorskip("av2.evaluation.detection.eval")
    from av2.evaluation.detection.eval import evaluate as av2_evaluate
    from av2.evaluation.detection.utils import DetectionCfg

    rng = np.random.default_rng(0)
    preds, frames = _random_scene(rng, 12)
    # One crowded frame: more than av2's 100 evaluated detections per category.
    crowd_boxes = np.array([[x, 0.0, 0.8, 4.5, 1.9, 1.6, 0.0] for x in np.arange(-60.0, 60.0, 0.5)])
    crowd_gt = crowd_boxes[::4]
    preds.append(_dets(crowd_boxes, rng.random(len(crowd_boxes)), [CAR] * len(crowd_boxes)))
    frames.append(_frame(crowd_gt, [CAR] * len(crowd_gt), [10] * len(crowd_gt)))
    dts, gts, names = _to_av2(preds, frames)
    cfg = DetectionCfg(categories=tuple(names.values()), eval_only_roi_instances=False)
    _, _, metrics = av2_evaluate(dts, gts, cfg, n_jobs=1)
    ours = evaluate(preds, frames)
    values = []
    for label, av2_name in names.items():
        theirs = float(metrics.loc[av2_name, "AP"])
        mine = ours["classes"][CLASS_NAMES[label]]["ap_center"]
        values.append(theirs)
        assert mine == pytest.approx(theirs, abs=0.01), (av2_name, mine, theirs)
    assert len(set(values)) == len(values) and 0 < min(values) and max(values) < 1  # a non-trivial check


def test_heading_errors_full_angle_and_one_metre_match():
    from fsd.evaluate import heading_errors

    gt = np.array([[0.0, 0, 0, 4, 2, 1.5, 0.1], [10.0, 0, 0, 4, 2, 1.5, 3.0], [30.0, 0, 0, 4, 2, 1.5, 0.0]])
    det = np.array(
        [
            [0.3, 0, 0, 4, 2, 1.5, 0.1 + math.pi],  # flipped, lower score
            [0.2, 0.1, 0, 4, 2, 1.5, 0.2],  # right way, best score: the one matched
            [10.5, 0, 0, 4, 2, 1.5, -3.0],  # wraps around: error 2pi - 6 = 0.283
            [31.5, 0, 0, 4, 2, 1.5, 0.0],  # 1.5 m away: no match
        ]
    )
    err = heading_errors([(det, np.array([0.5, 0.9, 0.8, 0.9]), gt)])
    np.testing.assert_allclose(np.sort(err), [0.1, 2 * math.pi - 6.0], atol=1e-9)


def _bootstrap_world(seed: int = 0, num_frames: int = 30):
    """Frames of 3 cars each; a model that finds them all with noisy scores and one false positive."""
    rng = np.random.default_rng(seed)
    frames, preds = [], []
    for _ in range(num_frames):
        cars = [_car(float(x), float(y)) for x, y in rng.uniform(-40, 40, (3, 2))]
        frames.append(_frame(cars, [CAR] * 3))
        fp = _car(float(rng.uniform(50, 60)), 0.0)
        preds.append(_dets(cars + [fp], rng.uniform(0.2, 1.0, 4), [CAR] * 4))
    return frames, preds


def test_weighted_ap_equals_ap_of_duplicated_detections():
    from fsd.evaluate import _weighted_voc_ap

    rng = np.random.default_rng(3)
    tp = rng.random(40) < 0.6
    w = rng.integers(0, 4, 40)
    dup = np.repeat(tp, w)
    num_gt = int(tp.sum() * 2)
    assert _weighted_voc_ap(tp, w, num_gt) == pytest.approx(voc_ap(dup, num_gt))
    assert _weighted_voc_ap(tp, np.ones(40, np.int64), 25) == pytest.approx(voc_ap(tp, 25))


def test_paired_bootstrap_identical_models_differ_by_nothing_and_full_ap_matches_evaluate():
    from fsd.evaluate import paired_bootstrap

    frames, preds = _bootstrap_world()
    res = paired_bootstrap([preds, preds], frames, samples=50, seed=1)
    car = res["classes"]["car"]
    assert car["ap"][0] == pytest.approx(evaluate(preds, frames)["classes"]["car"]["ap_3d"]["0.5"])
    assert car["diff"][1] == {"mean": 0.0, "lo": 0.0, "hi": 0.0, "below": 0.0}
    assert car["std"][0] > 0  # resampling frames moves the AP
    assert res["classes"]["truck"]["ap"] == [None, None]  # no truck GT
    assert res["heading"]["ap"] == [1.0, 1.0]
    json.dumps(res)


def test_paired_bootstrap_sees_a_model_that_loses_a_third_of_the_cars():
    from fsd.evaluate import paired_bootstrap

    frames, preds = _bootstrap_world()
    worse = [
        _dets(p.boxes[1:], p.scores[1:], p.labels[1:]) for p in preds
    ]  # drops the first car of each frame
    res = paired_bootstrap([preds, worse], frames, samples=200, seed=2)
    d = res["classes"]["car"]["diff"][1]
    assert d["hi"] < 0 and d["below"] == 1.0
    assert d["lo"] <= d["mean"] <= d["hi"]
    with pytest.raises(ValueError, match="predictions for"):
        paired_bootstrap([preds, worse[:-1]], frames)
