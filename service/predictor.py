"""Predictor: owns the FSD detector, moves each cloud into the canonical frame and its boxes back.

One instance lives on the worker's predictor thread (never on a zenoh thread). Each cloud carries its
sensor's ``canonical_from_sensor`` [4, 4] and intensity scale; the model sees ``[N, 4]`` float32 points
(x, y, z, intensity in [0, 1]) with the ground at z = 0, and the boxes come back in the cloud's own frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from service.settings import StartupError

if TYPE_CHECKING:
    from fsd.structures import Detections


@dataclass(frozen=True)
class SensorTransform:
    """How one cloud reaches the canonical frame: canonical_from_sensor [4, 4] float64 and intensity scale."""

    canonical_from_sensor: np.ndarray
    intensity_scale: float = 1.0

    @property
    def is_identity(self) -> bool:
        return bool(np.array_equal(self.canonical_from_sensor, np.eye(4)))


IDENTITY = SensorTransform(np.eye(4), 1.0)


def model_points(points: np.ndarray, fields: tuple[str, ...], transform: SensorTransform) -> np.ndarray:
    """Canonical model input [N, 4] float32 (x, y, z, intensity) from a cloud [N, F] with named columns.

    Columns are picked by name (intensity is 0 when absent), intensity is scaled and clipped to [0, 1],
    and xyz is moved by ``canonical_from_sensor``. Always returns a new writable array.
    """
    out = np.empty((len(points), 4), dtype=np.float32)  # [N, 4]
    if fields[:4] == ("x", "y", "z", "intensity"):
        out[:] = points[:, :4]  # the common layout: one contiguous copy
    else:
        for j, name in enumerate(("x", "y", "z")):
            out[:, j] = points[:, fields.index(name)]
        out[:, 3] = points[:, fields.index("intensity")] if "intensity" in fields else 0.0
    intensity = out[:, 3]
    if transform.intensity_scale != 1.0:
        intensity *= np.float32(transform.intensity_scale)
    np.clip(intensity, 0.0, 1.0, out=intensity)
    if not transform.is_identity and len(out):
        rot = transform.canonical_from_sensor[:3, :3]
        shift = transform.canonical_from_sensor[:3, 3]
        out[:, :3] = (out[:, :3].astype(np.float64) @ rot.T + shift).astype(np.float32)
    return out


class Predictor:
    """The detector plus frame handling: ``predict`` takes canonical-ready clouds, returns sensor-frame boxes."""

    def __init__(self, detector, extra_latency_s: float = 0.0):
        self.detector = detector
        self.extra_latency_s = extra_latency_s

    @property
    def class_names(self) -> tuple[str, ...]:
        return tuple(self.detector.class_names)

    def predict(self, clouds: list[np.ndarray], transforms: list[SensorTransform]) -> list[Detections]:
        """Detections per cloud, boxes in each cloud's own frame; clouds are [N_i, 4] canonical float32."""
        results = self.detector.predict(clouds)
        if len(results) != len(clouds):
            raise RuntimeError(f"detector returned {len(results)} results for {len(clouds)} clouds")
        out = []
        for det, tf in zip(results, transforms, strict=True):
            out.append(det if tf.is_identity else det.transformed(np.linalg.inv(tf.canonical_from_sensor)))
        if self.extra_latency_s > 0:
            time.sleep(self.extra_latency_s)
        return out

    def warm_up(self, num_points: int, seed: int = 0) -> float:
        """Run the model once on a synthetic cloud (ground plane + a box of points); returns seconds taken."""
        if num_points <= 0:
            return 0.0
        rng = np.random.default_rng(seed)
        ground = rng.uniform([-40, -40, -0.05, 0], [40, 40, 0.05, 1], size=(num_points * 9 // 10, 4))
        car = rng.uniform([8, -1, 0.0, 0], [12.5, 1, 1.6, 1], size=(num_points - len(ground), 4))
        cloud = np.concatenate([ground, car]).astype(np.float32)  # [N, 4]
        t0 = time.perf_counter()
        self.detector.predict([cloud])
        return time.perf_counter() - t0


def load_predictor(checkpoint: str, device: str, extra_latency_ms: float = 0.0) -> Predictor:
    """Load the FSD detector for the service; StartupError with the cause when it cannot be loaded."""
    try:
        import fsd

        detector = fsd.load_detector(checkpoint, device=device)
    except FileNotFoundError as exc:
        raise StartupError(f"checkpoint not found: {exc}") from None
    except (RuntimeError, ValueError, KeyError, ImportError, OSError) as exc:
        raise StartupError(f"could not load the detector {checkpoint!r} on {device!r}: {exc}") from None
    return Predictor(detector, extra_latency_s=extra_latency_ms / 1e3)
