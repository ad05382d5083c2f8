"""Per-sensor mounting: how each sensor's clouds reach the canonical frame (issue 17, zero-config sensors).

An explicit per-sensor settings entry always wins. A sensor without one gets a ``MountCalibrator``
(``fsd.data.calibrate``: ground plane -> height, roll, pitch; intensity range) fed with its own clouds in
the sensor frame, decimated to ``calibrate_max_points``: every cloud until the estimate is "ok" (or its
window is full), then one cloud per ``calibrate_period_s`` to notice a sensor that moved. Only an "ok"
estimate is applied; any other status (pending, unstable, no ground, ...) is reported, and the sensor keeps
the transform of its last ok estimate ("held") or, before its first ok estimate, the identity. A new ok
estimate replaces the held one. With ``calibrate`` off such a sensor uses the identity. A cloud whose
``frame_id`` is ``canonical`` (schemas.CANONICAL_FRAME_ID: simulated clouds, ``fsd-service publish --frame
canonical``) is already in the canonical frame: nothing is estimated, the identity is applied and nothing
is logged (an estimate on it would only find the ground "above the sensor"). Runs on the
predictor thread only (docs/ARCHITECTURE.md §4.1); not thread-safe.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from fsd.data.calibrate import MountCalibrator, MountEstimate
from schemas.messages import CANONICAL_FRAME_ID
from service.predictor import IDENTITY, SensorTransform
from service.settings import SensorSettings, WorkerSettings

#: MountV1.source, plus "canonical": the clouds arrive in the canonical frame (sent as source "off", applied).
MountSourceName = Literal["settings", "estimated", "off", "canonical"]


def calibration_points(points: np.ndarray, fields: tuple[str, ...], max_points: int) -> np.ndarray:
    """[M, 4] float32 (x, y, z, raw intensity) of a cloud [N, F], strided down to about max_points rows.

    Intensity keeps its raw range (the estimate detects the scale) and is 0 without an intensity column; the
    row of the cloud's largest intensity is always kept, so decimation never hides the range.
    """
    step = max(1, -(-len(points) // max_points))  # ceil(N / max_points)
    cols = [fields.index(c) for c in ("x", "y", "z")]
    has_i = "intensity" in fields
    rows = np.arange(0, len(points), step)  # [M]
    if has_i and len(points):  # points are finite: the codec rejects (or drops) non-finite rows
        rows = np.append(rows, int(np.argmax(points[:, fields.index("intensity")])))
    out = np.zeros((len(rows), 4), dtype=np.float32)  # [M, 4]
    out[:, :3] = points[rows][:, cols]
    if has_i:
        out[:, 3] = points[rows, fields.index("intensity")]
    return out


@dataclass
class SensorMount:
    """The mounting state of one sensor: where its transform comes from and what is applied now."""

    source: MountSourceName
    transform: SensorTransform
    entry: SensorSettings | None = None  # the matching settings entry (source "settings")
    calibrator: MountCalibrator | None = None  # source "estimated"
    estimate: MountEstimate | None = None  # the calibrator's latest window estimate
    last_ok: MountEstimate | None = None  # the latest ok estimate: its transform is the one applied
    fitted: int = 0  # clouds fed to the calibrator so far
    last_fit_s: float = float("-inf")  # time.monotonic() of the last fit

    @property
    def applied(self) -> bool:
        """Whether the transform in use moves the clouds (settings, or an ok estimate, current or held)."""
        return self.source in ("settings", "canonical") or self.last_ok is not None

    @property
    def held(self) -> bool:
        """Whether the latest estimate is not ok while the last ok estimate's transform stays applied."""
        return self.last_ok is not None and self.estimate is not None and not self.estimate.ok

    @property
    def status(self) -> str:
        if self.source == "settings":
            return "ok"
        if self.source == "canonical":
            return "off"
        if self.source == "off":
            return "off"
        return "pending" if self.estimate is None else self.estimate.status


class SensorMounts:
    """Transforms of every sensor seen, by sensor id: settings entry, estimate from the clouds, or identity.

    ``on_update(sensor_id, key, mount, changed)`` is called when a sensor is first seen and after every fit;
    ``changed`` tells whether its status changed (first sight counts): the worker updates health each time
    and logs once per change.
    """

    def __init__(
        self,
        settings: WorkerSettings,
        on_update: Callable[[str, str, SensorMount, bool], None] | None = None,
        window: int = 10,
        min_clouds: int = 3,
    ):
        self.settings = settings
        self.on_update = on_update
        self.window = window
        self.min_clouds = min_clouds
        self._mounts: dict[tuple[str, str], SensorMount] = {}

    def get(self, sensor_id: str, key: str) -> SensorMount | None:
        return self._mounts.get((sensor_id, key))

    def _new(self, sensor_id: str, key: str, canonical: bool = False) -> SensorMount:
        entry = self.settings.sensor_for(sensor_id, key)
        if entry is not None:
            return SensorMount("settings", SensorTransform(entry.transform(), entry.intensity_scale), entry)
        if canonical:
            return SensorMount("canonical", IDENTITY)
        if not self.settings.calibrate:
            return SensorMount("off", IDENTITY)
        return SensorMount("estimated", IDENTITY, calibrator=MountCalibrator(self.window, self.min_clouds))

    def transform_for(
        self,
        sensor_id: str,
        key: str,
        points: np.ndarray,
        fields: tuple[str, ...],
        now_s: float | None = None,
        frame_id: str | None = None,
    ) -> SensorTransform:
        """The transform for this cloud [N, F] (in frame_id), after feeding it to the sensor's estimate if due.

        A cloud in CANONICAL_FRAME_ID gets the identity and feeds no estimate; a sensor that switches between
        canonical and sensor-frame clouds starts its mount afresh (a settings entry always stays)."""
        now_s = time.monotonic() if now_s is None else now_s
        canonical = frame_id == CANONICAL_FRAME_ID
        mount = self._mounts.get((sensor_id, key))
        if mount is not None and mount.source != "settings" and (mount.source == "canonical") != canonical:
            mount = None
        first = mount is None
        if mount is None:
            mount = self._mounts[(sensor_id, key)] = self._new(sensor_id, key, canonical)
            if self.on_update is not None:  # health knows the sensor's source before any fit (or failure)
                self.on_update(sensor_id, key, mount, False)
        before = mount.status
        fitted = False
        cal = mount.calibrator
        if cal is not None:
            settled = (mount.estimate is not None and mount.estimate.ok) or mount.fitted >= self.window
            if not settled or now_s - mount.last_fit_s >= self.settings.calibrate_period_s:
                cal.update(calibration_points(points, fields, self.settings.calibrate_max_points))
                mount.fitted += 1
                fitted = True
                mount.last_fit_s = now_s
                est = mount.estimate = cal.estimate()
                if est.ok:  # a new ok estimate replaces the applied (or held) one
                    mount.last_ok = est
                    mount.transform = SensorTransform(est.canonical_from_sensor, 1.0 / est.intensity_scale)
                # not ok: the last ok estimate's transform stays (held), the identity before any
        if (first or fitted) and self.on_update is not None:
            self.on_update(sensor_id, key, mount, first or mount.status != before)
        return mount.transform
