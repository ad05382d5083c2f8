"""The one bridge between ``fsd`` results and ``schemas`` messages (DESIGN.md §2 boundaries)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from schemas import BoxV1, DetectionsV1, FrameTimingV1, ModelInfoV1, PointCloudV1

if TYPE_CHECKING:
    from fsd.structures import Detections


def model_info(detector) -> ModelInfoV1:
    """ModelInfoV1 of a loaded fsd detector (name, version, preset, device)."""
    return ModelInfoV1(
        name=str(detector.name),
        version=str(detector.version),
        preset=str(detector.preset),
        device=str(detector.device),
    )


def detections_message(
    det: Detections,
    header: PointCloudV1,
    worker_id: str,
    model: ModelInfoV1,
    timing: FrameTimingV1,
) -> DetectionsV1:
    """DetectionsV1 for one cloud: header echoed, boxes [M, 7] (in the cloud's frame) highest score first."""
    order = np.argsort(-np.asarray(det.scores, dtype=np.float64), kind="stable")  # [M]
    boxes = np.asarray(det.boxes, dtype=np.float64)[order].tolist()  # [M, 7]
    scores = np.asarray(det.scores, dtype=np.float64)[order].tolist()
    labels = np.asarray(det.labels, dtype=np.int64)[order].tolist()
    names = tuple(det.class_names)
    out = tuple(
        BoxV1(
            label=names[lab], label_id=lab, score=s, x=b[0], y=b[1], z=b[2], l=b[3], w=b[4], h=b[5], yaw=b[6]
        )
        for b, s, lab in zip(boxes, scores, labels, strict=True)
    )
    return DetectionsV1(
        sensor_id=header.sensor_id,
        frame_id=header.frame_id,
        stamp_ns=header.stamp_ns,
        seq=header.seq,
        worker_id=worker_id,
        model=model,
        class_names=names,
        boxes=out,
        timing=timing,
    )


def detections_from_message(msg: DetectionsV1) -> Detections:
    """fsd.Detections (boxes [M, 7] float32, scores [M], labels [M] int64) back from a DetectionsV1."""
    from fsd.structures import Detections

    boxes = np.array([[b.x, b.y, b.z, b.l, b.w, b.h, b.yaw] for b in msg.boxes], dtype=np.float32).reshape(
        -1, 7
    )
    scores = np.array([b.score for b in msg.boxes], dtype=np.float32)
    labels = np.array([b.label_id for b in msg.boxes], dtype=np.int64)
    return Detections(boxes, scores, labels, tuple(msg.class_names))
