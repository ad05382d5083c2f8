"""Conventions shared by every part of the detector: frame, box format, class list, typed bundles.

Frame: right-handed, x forward, y left, z up; metres, radians. The model works in one canonical frame
with the ground at z = 0 below the sensor. Every reader returns points and boxes in that frame, plus the
4 x 4 transform ``canonical_from_sensor`` so detections can be reported back in the file's own frame.

Box: ``(x, y, z, l, w, h, yaw)``; ``(x, y, z)`` is the gravity centre, ``l`` runs along the heading,
yaw is counter-clockwise from +x, wrapped to [-pi, pi).

Points: float32 ``[N, F]`` with columns ``x, y, z, intensity`` (intensity in [0, 1]) and optional extras.
A batch is the concatenation of its clouds plus ``batch_idx [N]`` int64.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

#: Detector classes, in label order. Truck and bus are the paper's "large vehicles" (8-18 m).
CLASS_NAMES: tuple[str, ...] = ("car", "truck", "bus", "pedestrian", "cyclist")

#: Vehicle classes, used by the paper's vehicle-length breakdown (Table 3).
VEHICLE_CLASSES: tuple[str, ...] = ("car", "truck", "bus")

BOX_DIM = 7  # x, y, z, l, w, h, yaw


def wrap_angle(yaw: npt.ArrayLike) -> np.ndarray:
    """Wrap angles [any] radians to [-pi, pi)."""
    return (np.asarray(yaw) + np.pi) % (2 * np.pi) - np.pi


def transform_points(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Apply a 4 x 4 rigid transform to the xyz columns of points [N, F]; other columns are kept."""
    out = np.array(points, dtype=np.float32, copy=True)  # [N, F]
    if len(out) == 0:
        return out
    rot = transform[:3, :3]
    out[:, :3] = (points[:, :3].astype(np.float64) @ rot.T + transform[:3, 3]).astype(np.float32)
    return out


def transform_boxes(boxes: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Apply a 4 x 4 rigid transform to boxes [M, 7] (x, y, z, l, w, h, yaw).

    The yaw update uses the rotation's effect on the heading vector projected to the xy-plane, which is
    exact for rotations about z (the usual sensor-to-canonical case) and a close approximation for the
    small roll/pitch of a mounted LiDAR.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, BOX_DIM)
    out = boxes.copy()  # [M, 7]
    if len(out) == 0:
        return out.astype(np.float32)
    rot = transform[:3, :3]
    out[:, :3] = boxes[:, :3] @ rot.T + transform[:3, 3]
    heading = np.stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6]), np.zeros(len(boxes))], axis=1)  # [M, 3]
    heading = heading @ rot.T
    out[:, 6] = wrap_angle(np.arctan2(heading[:, 1], heading[:, 0]))
    return out.astype(np.float32)


#: What a user may give as score thresholds: one value, values in class order, or a class -> value map.
ScoreThreshSpec = float | str | Sequence[float] | Mapping[str, float]


def score_thresholds(spec: ScoreThreshSpec, class_names: Sequence[str] = CLASS_NAMES) -> tuple[float, ...]:
    """Per-class minimum scores [K] in class order, from a user's spec (the CLI's and the service's).

    Accepted: one value for every class (``0.3``, ``"0.3"``); an Autoware-style list in class order
    (``"0.4,0.3,0.3,0.3,0.3"`` or ``[0.4, 0.3, ...]``, exactly K values); a ``class:value`` map
    (``"car:0.4,pedestrian:0.3"`` or ``{"car": 0.4}``) where unnamed classes get 0, or the one bare value
    the map may also hold (``"0.2,car:0.4"``). Values are in [0, 1]; a ValueError names the bad entry.
    """
    names = tuple(class_names)
    k = len(names)

    def value(text: object, what: str) -> float:
        try:
            v = float(text)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise ValueError(f"score threshold {what}: {text!r} is not a number") from None
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"score threshold {what}: {v} is outside [0, 1]")
        return v

    entries: list[tuple[str | None, object]] = []  # (class or None for the default, value)
    in_order: list[object] | None = None  # values in class order
    if isinstance(spec, Mapping):
        entries = [(str(c), v) for c, v in spec.items()]
    elif isinstance(spec, (int, float)):
        return (value(spec, "for all classes"),) * k
    elif isinstance(spec, str):
        parts = [p.strip() for p in spec.replace(";", ",").split(",") if p.strip()]
        if not parts:
            raise ValueError("score threshold: empty value (give 0.3, a list in class order, or car:0.4,...)")
        if len(parts) == 1 and ":" not in parts[0]:
            return (value(parts[0], "for all classes"),) * k
        if any(":" in p for p in parts):
            entries = [
                (c.strip(), v) if sep else (None, c) for c, sep, v in (p.partition(":") for p in parts)
            ]
        else:
            in_order = list(parts)
    else:
        in_order = list(spec)
    if in_order is not None:
        if len(in_order) != k:
            raise ValueError(
                f"score thresholds: {len(in_order)} values for {k} classes; give one per class in the order "
                f"{', '.join(names)}, or a class:value map"
            )
        return tuple(value(v, f"for {c}") for c, v in zip(names, in_order, strict=True))
    defaults = [v for c, v in entries if c is None]
    if len(defaults) > 1:
        raise ValueError(
            f"score thresholds: {len(defaults)} values without a class; at most one (the default)"
        )
    out = [value(defaults[0], "default") if defaults else 0.0] * k
    for c, v in entries:
        if c is None:
            continue
        if c not in names:
            raise ValueError(f"score threshold for {c!r}: no such class; classes are {', '.join(names)}")
        out[names.index(c)] = value(v, f"for {c}")
    return tuple(out)


@dataclass(frozen=True)
class Detections:
    """Detections for one cloud: boxes [M, 7] float32, scores [M] float32, labels [M] int64."""

    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    class_names: tuple[str, ...] = CLASS_NAMES

    def __post_init__(self) -> None:
        if self.boxes.ndim != 2 or self.boxes.shape[1] != BOX_DIM:
            raise ValueError(f"boxes must be [M, 7], got {self.boxes.shape}")
        if not (len(self.boxes) == len(self.scores) == len(self.labels)):
            raise ValueError("boxes, scores and labels must have the same length")

    def __len__(self) -> int:
        return len(self.boxes)

    @property
    def names(self) -> list[str]:
        """Class name of each detection."""
        return [self.class_names[int(i)] for i in self.labels]

    def transformed(self, transform: np.ndarray) -> Detections:
        """The same detections with boxes moved by a 4 x 4 rigid transform."""
        return Detections(transform_boxes(self.boxes, transform), self.scores, self.labels, self.class_names)

    def above(self, thresholds: Sequence[float]) -> Detections:
        """The detections whose score is at least their class's threshold (thresholds [K], class order)."""
        if len(thresholds) != len(self.class_names):
            raise ValueError(f"{len(thresholds)} score thresholds for {len(self.class_names)} classes")
        keep = self.scores >= np.asarray(thresholds, np.float32)[self.labels]  # [M]
        return Detections(self.boxes[keep], self.scores[keep], self.labels[keep], self.class_names)

    @staticmethod
    def empty(class_names: tuple[str, ...] = CLASS_NAMES) -> Detections:
        return Detections(
            np.zeros((0, BOX_DIM), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64), class_names
        )


@dataclass(frozen=True)
class Frame:
    """One labelled LiDAR frame in the canonical frame (ground at z = 0).

    points: [N, F] float32 (x, y, z, intensity in [0, 1], extras); boxes: [M, 7] float32 gravity-centre
    boxes; labels: [M] int64 indices into CLASS_NAMES (-1 for classes the detector does not know);
    num_points: [M] int64 point counts stored with the labels when the source has them, else None;
    canonical_from_sensor: [4, 4] float64 transform from the file's frame into the canonical frame.
    """

    points: np.ndarray
    boxes: np.ndarray
    labels: np.ndarray
    name: str = ""
    num_points: np.ndarray | None = None
    canonical_from_sensor: np.ndarray = field(default_factory=lambda: np.eye(4))

    @property
    def sensor_from_canonical(self) -> np.ndarray:
        return np.linalg.inv(self.canonical_from_sensor)
