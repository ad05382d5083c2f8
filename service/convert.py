"""The one bridge between ``fsd`` results and ``schemas`` messages (docs/ARCHITECTURE.md §2 boundaries)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from schemas import BoxV1, DetectionsV1, FrameTimingV1, ModelInfoV1, MountV1, PointCloudV1

if TYPE_CHECKING:
    from fsd.structures import Detections
    from service.mount import SensorMount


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


def _finite(value: float, digits: int) -> float | None:
    return round(float(value), digits) if np.isfinite(value) else None


def mount_message(mount: SensorMount) -> MountV1:
    """MountV1 of one sensor's mounting state: the settings entry, the latest estimate, or estimation off.

    While held (the latest estimate not ok after an ok one) status and reason are the latest estimate's and the
    values are the last ok estimate's: the transform still applied.
    """
    if mount.source == "settings" and mount.entry is not None:
        tf = mount.entry.transform()  # [4, 4] canonical_from_sensor; ZYX angles of its rotation
        return MountV1(
            source="settings",
            status="ok",
            reason="",
            applied=True,
            height_m=_finite(tf[2, 3], 4),
            roll_deg=_finite(np.degrees(np.arctan2(tf[2, 1], tf[2, 2])), 3),
            pitch_deg=_finite(np.degrees(-np.arcsin(np.clip(tf[2, 0], -1.0, 1.0))), 3),
            intensity_scale=1.0 / mount.entry.intensity_scale,
            confidence=1.0,
            num_clouds=0,
            num_ground_points=0,
        )
    if (
        mount.source == "canonical"
    ):  # on the wire "off" (nothing estimated), but the identity is right: applied
        return MountV1(
            source="off",
            status="off",
            reason="the clouds arrive in the canonical frame (frame_id 'canonical'): no mount estimate is needed",
            applied=True,
            height_m=0.0,
            roll_deg=0.0,
            pitch_deg=0.0,
            intensity_scale=1.0,
            confidence=1.0,
            num_clouds=0,
            num_ground_points=0,
        )
    est = mount.estimate
    if mount.source == "off" or est is None:
        off = mount.source == "off"
        return MountV1(
            source=mount.source,
            status="off" if off else "pending",
            reason="mount estimation is off (--no-calibrate): clouds are taken as canonical"
            if off
            else "no cloud seen yet",
            applied=False,
            intensity_scale=1.0,
            confidence=0.0,
            num_clouds=0,
            num_ground_points=0,
        )
    # held: the latest estimate's status and reason, the values of the last ok one (what is applied)
    used = est if est.ok or mount.last_ok is None else mount.last_ok
    return MountV1(
        source="estimated",
        status=est.status,
        reason=est.reason,
        applied=mount.applied,
        held=mount.held,
        height_m=_finite(used.height, 4),
        roll_deg=_finite(np.degrees(used.roll), 3),
        pitch_deg=_finite(np.degrees(used.pitch), 3),
        intensity_scale=float(used.intensity_scale),
        confidence=round(min(1.0, max(0.0, float(used.confidence))), 3),
        num_clouds=int(used.num_clouds),
        num_ground_points=int(used.num_ground_points),
    )
