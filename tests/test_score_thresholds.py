"""Per-class score thresholds (fsd.structures.score_thresholds, Detections.above): every accepted form."""

from __future__ import annotations

import numpy as np
import pytest

from fsd.structures import CLASS_NAMES, Detections, score_thresholds

K = len(CLASS_NAMES)  # car, truck, bus, pedestrian, cyclist


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        (0.3, (0.3,) * K),
        (0, (0.0,) * K),
        ("0.3", (0.3,) * K),
        ("0.4,0.3,0.3,0.2,0.25", (0.4, 0.3, 0.3, 0.2, 0.25)),  # Autoware: one per class, class order
        ([0.4, 0.3, 0.3, 0.2, 0.25], (0.4, 0.3, 0.3, 0.2, 0.25)),
        ("car:0.4,pedestrian:0.3", (0.4, 0.0, 0.0, 0.3, 0.0)),
        (" car : 0.4 ; cyclist:0.5 ", (0.4, 0.0, 0.0, 0.0, 0.5)),
        ("0.2,car:0.4", (0.4, 0.2, 0.2, 0.2, 0.2)),  # a bare value in a map is the default
        ({"bus": 0.6}, (0.0, 0.0, 0.6, 0.0, 0.0)),
    ],
)
def test_accepted_forms(spec, expected):
    assert score_thresholds(spec) == pytest.approx(expected)


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("0.4,0.3", "2 values for 5 classes; give one per class in the order car, truck"),
        ("van:0.3", "'van': no such class; classes are car, truck, bus, pedestrian, cyclist"),
        ("car:high", "for car: 'high' is not a number"),
        ("1.5", "for all classes: 1.5 is outside \\[0, 1\\]"),
        ("car:-0.1", "for car: -0.1 is outside"),
        ("0.1,0.2,car:0.3", "2 values without a class"),
        ("", "empty value"),
    ],
)
def test_errors_name_the_entry(spec, match):
    with pytest.raises(ValueError, match=match):
        score_thresholds(spec)


def test_custom_class_list():
    assert score_thresholds("sign:0.7", ("car", "sign")) == (0.0, 0.7)
    assert score_thresholds("0.1,0.2", ("car", "sign")) == (0.1, 0.2)


def test_detections_above_keeps_per_class():
    boxes = np.zeros((4, 7), np.float32)
    det = Detections(boxes, np.array([0.5, 0.35, 0.35, 0.1], np.float32), np.array([0, 0, 3, 4]))
    kept = det.above(score_thresholds("car:0.4,pedestrian:0.3,cyclist:0.1"))
    np.testing.assert_array_equal(kept.labels, [0, 3, 4])  # the 0.35 car is dropped, the 0.35 pedestrian kept
    np.testing.assert_array_equal(kept.scores, np.array([0.5, 0.35, 0.1], np.float32))
    assert len(det.above((0.0,) * K)) == 4 and len(Detections.empty().above((0.5,) * K)) == 0
    with pytest.raises(ValueError, match="2 score thresholds for 5 classes"):
        det.above((0.1, 0.2))
