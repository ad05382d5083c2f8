"""Sensor mounting from the data: ground plane (height, roll, pitch) and intensity scale of a LiDAR.

The model works in the canonical frame of docs/ARCHITECTURE.md Sec. 3 (ground at z = 0 below the sensor, level,
intensity in [0, 1]). A sensor of unknown mounting is brought there by an estimate from its own clouds:

1. a low-percentile height map: the lowest point of every 1 m cell of a near ring (3-15 m);
2. RANSAC (MSAC scoring) over those cell minima for the plane most of them lie on (normals within
   30 deg of +z);
3. least-squares refits on every ring point within a shrinking band (0.15 m, then 0.08 m) of the plane.

The plane gives the sensor height (distance of the origin above it) and the levelling rotation,
reported as roll and pitch (no yaw: the ground does not tell which way is forward). A cloud without
enough ground, with its plane above the sensor, or tilted beyond a limit gets a status that says so and
the identity transform. ``MountCalibrator`` refines the estimate over a window of clouds and flags it
"unstable" when the plane moves between clouds instead of averaging a guess. Pure numpy.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Literal, TypedDict

import numpy as np

from fsd.structures import Frame, transform_boxes, transform_points

#: Intensity ranges drivers use: values are divided by the smallest of these that holds the cloud's max.
INTENSITY_SCALES = (1.0, 255.0, 65535.0)

#: What an estimate says: "ok" (applied), "pending" (too few clouds yet), "unstable" (the plane moved
#: between clouds), "no_ground" (too few ground points), "above_sensor" (the lowest plane is above the
#: sensor), "tilt_limit" (the mount is tilted beyond the limit). Every status but "ok" means identity.
MountStatus = Literal["ok", "pending", "unstable", "no_ground", "above_sensor", "tilt_limit"]


class CalibrationWarning(UserWarning):
    """A mounting estimate failed (its reason is the message) and the identity transform is used."""


@dataclass(frozen=True)
class MountConfig:
    """Knobs of the ground-plane estimate; the defaults suit car- and robot-mounted spinning LiDARs."""

    r_min: float = 3.0  # m: inner radius of the ring searched for ground (skips the ego body)
    r_max: float = 15.0  # m: outer radius (near ground is denser and flatter)
    cell: float = 1.0  # m: height-map cell size
    ransac_iters: int = 300  # plane hypotheses tried
    ransac_thresh: float = 0.10  # m: MSAC truncation; a cell minimum within this supports the plane
    max_fit_tilt_deg: float = 30.0  # hypotheses steeper than this are walls or ramps, never ground
    tilt_limit_deg: float = 10.0  # a level plane further than this from +z is reported, not applied
    min_ground_points: int = 500  # fewer ground points in a cloud -> "no_ground"
    min_ground_cells: int = 30  # fewer supporting cells -> "no_ground"
    min_height: float = 0.05  # m: a plane closer than this to (or above) the sensor -> "above_sensor"
    seed: int = 0  # RANSAC sampling seed (estimates are reproducible)


@dataclass(frozen=True)
class MountEstimate:
    """A sensor mounting estimated from clouds: what to apply, what was measured, and how sure it is.

    canonical_from_sensor: [4, 4] float64, the transform to apply (levelling rotation, then z lift by
    ``height``); the identity unless status is "ok". height (m), roll and pitch (rad, ZYX Euler angles
    of the levelling rotation, i.e. the sensor's attitude: pitch > 0 tilts its x axis down, roll > 0
    tilts its y axis up) are what was measured, NaN when no plane was found. intensity_scale: the divisor
    bringing intensity into [0, 1] (1, 255, 65535, or the observed max above that). confidence in [0, 1];
    num_ground_points: ground points the plane rests on; num_clouds: clouds the estimate rests on.
    """

    canonical_from_sensor: np.ndarray
    height: float
    roll: float
    pitch: float
    intensity_scale: float
    confidence: float
    num_ground_points: int
    num_clouds: int
    status: MountStatus
    reason: str

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def tilt(self) -> float:
        """Angle (rad) between the measured ground normal and the sensor's z axis; NaN without a plane."""
        return float(np.arccos(np.clip(np.cos(self.roll) * np.cos(self.pitch), -1.0, 1.0)))

    @property
    def measured_transform(self) -> np.ndarray:
        """[4, 4] canonical-from-sensor of the measurement, applied or not (identity without a plane)."""
        if not np.isfinite(self.height):
            return np.eye(4)
        return mount_transform(self.height, self.roll, self.pitch)

    def summary(self) -> str:
        """One line for logs: status, height, roll, pitch, intensity scale, support."""
        if np.isfinite(self.height):
            geo = (
                f"height {self.height:.3f} m, roll {np.degrees(self.roll):+.2f} deg, "
                f"pitch {np.degrees(self.pitch):+.2f} deg"
            )
        else:
            geo = "no plane"
        return (
            f"mount {self.status}: {geo}, intensity /{self.intensity_scale:g}, confidence "
            f"{self.confidence:.2f} ({self.num_ground_points} ground points, {self.num_clouds} clouds)"
            + ("" if self.ok else f"; {self.reason}; using the identity transform")
        )


def detect_intensity_scale(values: np.ndarray) -> float:
    """The divisor bringing intensities into [0, 1]: the smallest of INTENSITY_SCALES that holds the max.

    values: [N] any numeric dtype; non-finite values are ignored. Above 65535 the observed max is used.
    An empty or all-zero input gives 1.
    """
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    vmax = float(v.max()) if len(v) else 0.0
    return next((s for s in INTENSITY_SCALES if vmax <= s), vmax)


def mount_transform(height: float, roll: float, pitch: float) -> np.ndarray:
    """Canonical-from-sensor [4, 4] float64: rotation Ry(pitch) @ Rx(roll), then lift z by ``height``."""
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    out = np.eye(4)
    out[:3, :3] = ry @ rx
    out[2, 3] = float(height)
    return out


def level_angles(normal: np.ndarray) -> tuple[float, float]:
    """(roll, pitch) rad such that Ry(pitch) @ Rx(roll) maps the unit ground ``normal`` [3] onto +z."""
    nx, ny, nz = (float(c) for c in normal)
    roll = float(np.arctan2(ny, nz))
    pitch = float(np.arctan2(-nx, np.hypot(ny, nz)))
    return roll, pitch


class _Measured(TypedDict):
    """What a plane fit measured: height (m), roll and pitch (rad), and the ground points it rests on."""

    height: float
    roll: float
    pitch: float
    num_ground_points: int


def _fail(
    status: MountStatus,
    reason: str,
    intensity_scale: float,
    num_clouds: int = 1,
    measured: _Measured | None = None,
) -> MountEstimate:
    return MountEstimate(
        canonical_from_sensor=np.eye(4),
        height=float(measured["height"]) if measured is not None else np.nan,
        roll=float(measured["roll"]) if measured is not None else np.nan,
        pitch=float(measured["pitch"]) if measured is not None else np.nan,
        intensity_scale=intensity_scale,
        confidence=0.0,
        num_ground_points=int(measured["num_ground_points"]) if measured is not None else 0,
        num_clouds=num_clouds,
        status=status,
        reason=reason,
    )


def _cell_minima(xyz: np.ndarray, cell: float) -> np.ndarray:
    """The lowest point [C, 3] of every xy cell holding at least 3 points: a low-percentile height map."""
    ij = np.floor(xyz[:, :2] / cell).astype(np.int64)  # [N, 2]
    key = (ij[:, 0] << 32) + (ij[:, 1] & 0xFFFFFFFF)  # [N]
    order = np.lexsort((xyz[:, 2], key))  # by cell, then z
    key_sorted = key[order]
    starts = np.flatnonzero(np.r_[True, key_sorted[1:] != key_sorted[:-1]])  # [C]
    counts = np.diff(np.r_[starts, len(key_sorted)])  # [C]
    return xyz[order[starts[counts >= 3]]]  # [C, 3]


def _ransac_plane(pts: np.ndarray, cfg: MountConfig) -> tuple[np.ndarray, float, int]:
    """Best plane (unit normal [3] with n_z > 0, offset d: n.p + d = 0) of pts [C, 3] and its support."""
    rng = np.random.default_rng(cfg.seed)
    tri = pts[rng.integers(0, len(pts), size=(cfg.ransac_iters, 3))]  # [H, 3, 3]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # [H, 3]
    norm = np.linalg.norm(normals, axis=1)
    valid = norm > 1e-9
    normals = normals[valid] / norm[valid, None]
    normals *= np.where(normals[:, 2:3] < 0, -1.0, 1.0)  # n_z >= 0
    keep = normals[:, 2] >= np.cos(np.radians(cfg.max_fit_tilt_deg))
    normals, anchor = normals[keep], tri[valid][keep, 0]  # [H', 3]
    if not len(normals):
        return np.array([0.0, 0.0, 1.0]), 0.0, 0
    offsets = -np.einsum("hc,hc->h", normals, anchor)  # [H']
    dist = np.abs(pts @ normals.T + offsets)  # [C, H']
    cost = np.minimum(dist, cfg.ransac_thresh) ** 2  # [C, H']: MSAC, truncated squared distance
    best = int(cost.sum(axis=0).argmin())
    return normals[best], float(offsets[best]), int((dist[:, best] < cfg.ransac_thresh).sum())


def _refit(pts: np.ndarray, normal: np.ndarray, offset: float, band: float) -> tuple[np.ndarray, float, int]:
    """Least-squares plane of the points of pts [N, 3] within ``band`` of (normal, offset)."""
    near = pts[np.abs(pts @ normal + offset) < band]  # [G, 3]
    if len(near) < 3:
        return normal, offset, len(near)
    centre = near.mean(axis=0)
    _, _, vt = np.linalg.svd(near - centre, full_matrices=False)
    n = vt[2] if vt[2, 2] >= 0 else -vt[2]
    return n, float(-n @ centre), len(near)


def estimate_mount(points: np.ndarray, cfg: MountConfig = MountConfig()) -> MountEstimate:
    """Mounting of the sensor that took one cloud: ground plane and intensity scale (see module doc).

    points: [N, >=3] (x, y, z[, intensity, ...]) in the sensor's own frame, metres; any yaw. Returns a
    MountEstimate with num_clouds = 1; its status says why it is not applied when it is not "ok".
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must be [N, >=3], got shape {pts.shape}")
    scale = detect_intensity_scale(pts[:, 3]) if pts.shape[1] > 3 else 1.0
    xyz = pts[:, :3].astype(np.float64)
    xyz = xyz[np.isfinite(xyz).all(axis=1)]
    rng = np.hypot(xyz[:, 0], xyz[:, 1])
    ring = xyz[(rng >= cfg.r_min) & (rng <= cfg.r_max)]  # [R, 3]
    where = f"within {cfg.r_min:g}-{cfg.r_max:g} m"
    if len(ring) < cfg.min_ground_points:
        return _fail("no_ground", f"no ground in view: only {len(ring)} points {where}", scale)
    cells = _cell_minima(ring, cfg.cell)
    normal, offset, support = (
        _ransac_plane(cells, cfg) if len(cells) >= 3 else (np.array([0.0, 0.0, 1.0]), 0.0, 0)
    )
    if support < cfg.min_ground_cells:
        return _fail(
            "no_ground",
            f"no ground in view: the best plane {where} spans {support} of {len(cells)} "
            f"{cfg.cell:g} m cells (need {cfg.min_ground_cells})",
            scale,
        )
    for band in (0.15, 0.08):
        normal, offset, num_ground = _refit(ring, normal, offset, band)
    roll, pitch = level_angles(normal)
    measured: _Measured = {"height": offset, "roll": roll, "pitch": pitch, "num_ground_points": num_ground}
    if num_ground < cfg.min_ground_points:
        return _fail(
            "no_ground",
            f"too few ground points: {num_ground} {where} (need {cfg.min_ground_points})",
            scale,
            measured=measured,
        )
    if offset < cfg.min_height:
        return _fail(
            "above_sensor",
            f"the lowest plane {where} is {-offset:.2f} m above the sensor: no ground below it",
            scale,
            measured=measured,
        )
    tilt = np.degrees(np.arccos(np.clip(normal[2], -1.0, 1.0)))
    if tilt > cfg.tilt_limit_deg:
        return _fail(
            "tilt_limit",
            f"the ground is tilted {tilt:.1f} deg from the sensor's z axis (limit {cfg.tilt_limit_deg:g} deg)",
            scale,
            measured=measured,
        )
    confidence = min(1.0, num_ground / (4.0 * cfg.min_ground_points)) * (support / len(cells))
    return MountEstimate(
        canonical_from_sensor=mount_transform(offset, roll, pitch),
        height=offset,
        roll=roll,
        pitch=pitch,
        intensity_scale=scale,
        confidence=float(confidence),
        num_ground_points=num_ground,
        num_clouds=1,
        status="ok",
        reason="",
    )


class MountCalibrator:
    """Incremental mounting estimate of one sensor over a window of its latest clouds.

    ``update(points)`` fits the cloud (``estimate_mount``) and keeps its result; ``estimate()`` combines
    the window: the median ground normal and height of the clouds whose fit is "ok", applied only when at
    least ``min_clouds`` of them agree and at least half the window found ground; otherwise "pending" or
    "unstable". They agree when the median absolute deviation of their heights is <= ``max_height_spread``
    (m) and that of their normals' angle to the median normal is <= ``max_tilt_spread_deg``: one odd cloud
    (a cambered road, a hill crest) does not make the window unstable, a plane that keeps moving does.
    The intensity scale is detected from the window's largest intensity. Not thread-safe: feed one sensor
    from one thread.
    """

    def __init__(
        self,
        window: int = 10,
        min_clouds: int = 3,
        max_height_spread: float = 0.05,
        max_tilt_spread_deg: float = 1.0,
        cfg: MountConfig = MountConfig(),
    ):
        if window < 1 or not 1 <= min_clouds <= window:
            raise ValueError(f"need window >= 1 and 1 <= min_clouds <= window, got {window}, {min_clouds}")
        self.cfg = cfg
        self.min_clouds = min_clouds
        self.max_height_spread = max_height_spread
        self.max_tilt_spread_deg = max_tilt_spread_deg
        self._fits: deque[MountEstimate] = deque(maxlen=window)
        self._intensity_max: deque[float] = deque(maxlen=window)

    @property
    def num_clouds(self) -> int:
        """Clouds in the window."""
        return len(self._fits)

    def update(self, points: np.ndarray) -> MountEstimate:
        """Fit one cloud [N, >=3] (sensor frame) into the window; returns that cloud's own estimate."""
        fit = estimate_mount(points, self.cfg)
        self._fits.append(fit)
        self._intensity_max.append(fit.intensity_scale)
        return fit

    def estimate(self) -> MountEstimate:
        """The window's combined estimate (status "pending" before any cloud)."""
        scale = detect_intensity_scale(np.asarray(self._intensity_max)) if self._intensity_max else 1.0
        n = len(self._fits)
        if not n:
            return _fail("pending", "no cloud seen yet", scale, num_clouds=0)
        good = [f for f in self._fits if f.ok]
        if not good:
            return _fail(self._fits[-1].status, f"in {n} of {n} clouds: {self._fits[-1].reason}", scale, n)
        normals = np.array([mount_transform(0.0, f.roll, f.pitch)[2, :3] for f in good])  # [G, 3]
        heights = np.array([f.height for f in good])  # [G]
        normal = np.median(normals, axis=0)
        normal /= np.linalg.norm(normal)
        height = float(np.median(heights))
        roll, pitch = level_angles(normal)
        tilt_spread = float(np.median(np.degrees(np.arccos(np.clip(normals @ normal, -1.0, 1.0)))))
        height_spread = float(np.median(np.abs(heights - height)))
        measured: _Measured = {
            "height": height,
            "roll": roll,
            "pitch": pitch,
            "num_ground_points": sum(f.num_ground_points for f in good),
        }
        if 2 * len(good) < n:
            bad = next(f for f in reversed(self._fits) if not f.ok)
            return _fail(
                "unstable",
                f"ground found in only {len(good)} of {n} clouds (last failure: {bad.reason})",
                scale,
                len(good),
                measured,
            )
        if height_spread > self.max_height_spread or tilt_spread > self.max_tilt_spread_deg:
            return _fail(
                "unstable",
                f"the ground plane moves between clouds: median deviation {height_spread:.3f} m in "
                f"height (limit {self.max_height_spread:g}), {tilt_spread:.2f} deg in tilt "
                f"(limit {self.max_tilt_spread_deg:g})",
                scale,
                len(good),
                measured,
            )
        if len(good) < self.min_clouds:
            return _fail(
                "pending", f"{len(good)} of the {self.min_clouds} clouds needed", scale, len(good), measured
            )
        confidence = float(np.mean([f.confidence for f in good])) * len(good) / n
        return MountEstimate(
            canonical_from_sensor=mount_transform(height, roll, pitch),
            intensity_scale=scale,
            confidence=confidence,
            num_clouds=len(good),
            status="ok",
            reason="",
            **measured,
        )


def calibrate_frame(frame: Frame, cfg: MountConfig = MountConfig()) -> tuple[Frame, MountEstimate]:
    """A frame still in its file's own frame, levelled and lifted by the mount estimated from its points.

    frame: as the pcd / npy / bin readers return it with their default (``canonical_from_sensor`` the
    identity; ValueError otherwise). Returns the moved frame, whose ``canonical_from_sensor`` is the
    estimate's, and the estimate; an estimate that is not "ok" leaves the frame as it was (the caller
    decides how to warn, e.g. with ``MountEstimate.summary``).
    """
    if not np.array_equal(frame.canonical_from_sensor, np.eye(4)):
        raise ValueError(
            f"{frame.name}: calibrate_frame needs a frame in its file's own frame (identity transform); "
            "pass ground_z_offset='auto' to the reader instead"
        )
    est = estimate_mount(frame.points, cfg)
    if not est.ok:
        return frame, est
    tf = est.canonical_from_sensor
    out = Frame(
        points=transform_points(frame.points, tf),
        boxes=transform_boxes(frame.boxes, tf),
        labels=frame.labels,
        name=frame.name,
        num_points=frame.num_points,
        canonical_from_sensor=tf,
    )
    return out, est
