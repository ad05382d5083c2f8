"""Per-class score thresholds in the service (issue 14 item 4): FSD_SCORE_THRESH / --score-thresh.

The setting takes what ``fsd.structures.score_thresholds`` takes; the worker resolves it against the
model's class names when the model loads (a bad class is a StartupError) and publishes only the boxes at
or above their class's threshold. A stand-in detector with known scores runs in an in-process worker on
a real loopback zenoh session.
"""

from __future__ import annotations

import io
import queue
import time

import numpy as np
import pytest
from service_helpers import free_port

from schemas import DetectionsV1
from service import cli
from service.codec import encode_cloud
from service.predictor import Predictor
from service.settings import StartupError, load_client_settings, load_worker_settings
from service.transport import MSGPACK, open_session
from service.worker import Worker

CLASSES = ("car", "pedestrian", "cyclist")


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    for name in list(os.environ):
        if name.startswith("FSD_") or name == "ZENOH_CONFIG":
            monkeypatch.delenv(name)


class _Detector:
    """Returns the same six boxes for every cloud: two per class, scores 0.2 and 0.6."""

    name, version, preset, device = "stub", "0", "test", "cpu"
    class_names = CLASSES

    def predict(self, clouds: list) -> list:
        from fsd.structures import Detections

        boxes = np.tile(np.array([[5.0, 0.0, 1.0, 4.0, 2.0, 1.5, 0.0]], np.float32), (6, 1))  # [6, 7]
        boxes[:, 0] += np.arange(6, dtype=np.float32) * 5.0
        scores = np.array([0.6, 0.2, 0.6, 0.2, 0.6, 0.2], np.float32)
        labels = np.array([0, 0, 1, 1, 2, 2], np.int64)
        return [Detections(boxes, scores, labels, CLASSES) for _ in clouds]


class _Predictor(Predictor):
    def warm_up(self, num_points: int, seed: int = 0) -> float:
        return 0.0


@pytest.mark.parametrize(
    "given, expected",
    [
        ("0.3", (0.3, 0.3, 0.3)),
        (0.3, (0.3, 0.3, 0.3)),
        ("0.1,0.2,0.3", (0.1, 0.2, 0.3)),
        ([0.1, 0.2, 0.3], (0.1, 0.2, 0.3)),
        ("car:0.4", (0.4, 0.0, 0.0)),
        ({"car": 0.4, "cyclist": 0.5}, (0.4, 0.0, 0.5)),
        ("0.2,car:0.4", (0.4, 0.2, 0.2)),
    ],
)
def test_forms_resolve_against_the_models_classes(given, expected) -> None:
    s = load_worker_settings(score_thresh=given)
    assert s.score_thresholds(CLASSES) == pytest.approx(expected)


def test_environment_and_flag(monkeypatch: pytest.MonkeyPatch) -> None:
    assert load_worker_settings().score_thresholds(CLASSES) is None
    monkeypatch.setenv("FSD_SCORE_THRESH", "car:0.5,0.1")
    assert load_worker_settings().score_thresholds(CLASSES) == pytest.approx((0.5, 0.1, 0.1))
    seen = []
    monkeypatch.setattr("service.worker.run_worker", lambda settings: seen.append(settings) or 0)
    assert cli.main(["run", "--score-thresh", "0.1,0.2,0.3", "--listen", "tcp/127.0.0.1:0"]) == 0
    assert seen[0].score_thresholds(CLASSES) == pytest.approx((0.1, 0.2, 0.3))


@pytest.mark.parametrize(
    "given, needle", [("1.5", "outside"), ("car:x", "not a number"), ("0.1,car:0.2,0.3", "at most one")]
)
def test_bad_values_are_refused_at_load(given: str, needle: str) -> None:
    with pytest.raises(StartupError, match=f"score_thresh.*{needle}"):
        load_worker_settings(score_thresh=given)


def _worker(port: int, score_thresh: str | None) -> Worker:
    settings = load_worker_settings(
        worker_id="thresh",
        listen=[f"tcp/127.0.0.1:{port}"],
        sharding="static",
        score_thresh=score_thresh,
        calibrate=False,
    )
    return Worker(settings, _Predictor(_Detector()), log=io.StringIO())


@pytest.mark.parametrize(
    "score_thresh, refused",
    [("car:0.3,truck:0.5", "'truck': no such class"), ("0.1,0.2", "2 values for 3 classes")],
)
def test_a_spec_that_does_not_fit_the_model_is_a_startup_error(score_thresh: str, refused: str) -> None:
    w = _worker(free_port(), score_thresh)
    with pytest.raises(StartupError, match=f"--score-thresh.*{refused}"):
        w.start(ready_timeout_s=30)


def test_the_worker_publishes_only_boxes_over_their_class_threshold() -> None:
    port = free_port()
    w = _worker(port, "0.1,car:0.5")  # cars need 0.5, the others 0.1
    w.start(ready_timeout_s=30)
    try:
        got: queue.Queue[bytes] = queue.Queue()
        with open_session(load_client_settings(connect=[f"tcp/127.0.0.1:{port}"])) as session:
            sub = session.declare_subscriber("fsd/detections", lambda s: got.put(s.payload.to_bytes()))
            pub = session.declare_publisher("lidar/front/points", encoding=MSGPACK)
            cloud = np.zeros((16, 4), np.float32)
            det = None
            deadline = time.monotonic() + 20.0
            while det is None and time.monotonic() < deadline:  # until the subscriber is matched
                pub.put(encode_cloud(cloud, "front", "front", 1, 0))
                try:
                    det = DetectionsV1.model_validate_json(got.get(timeout=0.5))
                except queue.Empty:
                    continue
            sub.undeclare()
        assert det is not None, "no DetectionsV1 within 20 s"
        assert sorted((b.label, round(b.score, 3)) for b in det.boxes) == [
            ("car", 0.6),
            ("cyclist", 0.2),
            ("cyclist", 0.6),
            ("pedestrian", 0.2),
            ("pedestrian", 0.6),
        ]
    finally:
        w.stop(5.0)
