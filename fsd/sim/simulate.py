"""Simulated LiDAR frames and the train / val / test datasets built from them.

One frame = one seed: ``np.random.default_rng(seed)`` draws the sensor, then the world, then the
returns, so a frame is bit-identical across runs and machines with the same numpy. Points come back in
the canonical frame (ground at z = 0 below the sensor, sensor at (0, 0, mount_height)), so
``Frame.canonical_from_sensor`` is the identity.

Labels keep every placed object, including those the sensor barely sees; ``Frame.num_points`` holds the
number of points inside each box (inclusive test) so training can ignore boxes with fewer than 5 points
and evaluation can treat them as "don't care".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from fsd.sim.config import SimConfig
from fsd.sim.raycast import GROUND_OWNER, RayHits, cast
from fsd.sim.scene import Scene, build_scene
from fsd.sim.sensors import SensorSetup, sample_sensor
from fsd.structures import Frame

#: The simulated splits (disjoint seed ranges, see SimDataset).
Split = Literal["train", "val", "test"]

SPLIT_SEED_BASE: dict[str, int] = {"train": 0, "val": 1_000_000, "test": 2_000_000}
SPLIT_SIZE = 1_000_000  # seeds per split; a split never reaches the next one's range


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Membership [N, M] bool of points [N, >=3] in upright boxes [M, 7] (inclusive faces)."""
    pts = np.asarray(points, dtype=np.float64)[:, :3]
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    if len(pts) == 0 or len(boxes) == 0:
        return np.zeros((len(pts), len(boxes)), dtype=bool)
    out = np.zeros((len(pts), len(boxes)), dtype=bool)
    order = np.argsort(pts[:, 0], kind="stable")
    xs = pts[order, 0]
    for j, (x, y, z, ln, w, h, yaw) in enumerate(boxes):
        # Points within the box's bounding radius in x (sorted search), then the exact box-frame test.
        rad = 0.5 * float(np.hypot(ln, w))
        lo, hi = (
            int(np.searchsorted(xs, x - rad, side="left")),
            int(np.searchsorted(xs, x + rad, side="right")),
        )
        idx = order[lo:hi]
        idx = idx[(np.abs(pts[idx, 1] - y) <= rad) & (np.abs(pts[idx, 2] - z) <= h / 2)]
        dx, dy = pts[idx, 0] - x, pts[idx, 1] - y
        c, s = np.cos(yaw), np.sin(yaw)
        out[idx, j] = (np.abs(c * dx + s * dy) <= ln / 2) & (np.abs(-s * dx + c * dy) <= w / 2)
    return out


@dataclass(frozen=True)
class SimResult:
    """A simulated frame with everything behind it (for tests and visualisation).

    owner: [N] int64 per point: object index (>= 0), -1 clutter, -2 ground. ray_index: [N] int64 ray of
    each point in the sensor grid; range_clean: [N] float64 noiseless range of each point (metres).
    """

    frame: Frame
    scene: Scene
    sensor: SensorSetup
    owner: np.ndarray
    ray_index: np.ndarray
    range_clean: np.ndarray
    hits: RayHits


def simulate(seed: int, cfg: SimConfig = SimConfig()) -> SimResult:
    """Simulate one frame under a seed, keeping the scene and per-point provenance."""
    rng = np.random.default_rng(seed)
    sensor = sample_sensor(rng, cfg)
    scene = build_scene(rng, cfg)
    hits = cast(sensor, scene.prims, scene.ground, cfg.max_range_m)
    dirs = sensor.directions()

    ray = np.nonzero(np.isfinite(hits.t) & (hits.t >= cfg.min_range_m))[0]
    t = hits.t[ray]
    d = dirs[ray]
    origin = sensor.origin
    pts_clean = origin[None, :] + t[:, None] * d  # [N, 3]
    owner = hits.owner[ray]
    refl = hits.refl[ray].copy()
    normal = hits.normal[ray].copy()
    on_ground = owner == GROUND_OWNER
    refl[on_ground] = scene.road.reflectivity(pts_clean[on_ground, 0], pts_clean[on_ground, 1])
    normal[on_ground] = scene.ground.normals(pts_clean[on_ground, 0], pts_clean[on_ground, 1])
    cos_inc = np.clip(np.abs((normal * d).sum(axis=1)), 0.0, 1.0)

    # Return model: random dropout, and loss of weak returns (dark, grazing or far surfaces).
    signal = refl * cos_inc * (50.0 / np.maximum(t, 1.0)) ** 2
    keep = (rng.uniform(size=len(t)) >= sensor.dropout) & (signal >= sensor.min_signal)
    noise = rng.normal(0.0, sensor.range_noise, len(t)) if sensor.range_noise > 0 else np.zeros(len(t))
    intensity = sensor.intensity_scale * refl * (0.2 + 0.8 * cos_inc)
    intensity = intensity + rng.normal(0.0, sensor.intensity_noise, len(t))
    t_noisy = np.clip(t + noise, cfg.min_range_m, cfg.max_range_m)

    ray, t, d, owner = ray[keep], t[keep], d[keep], owner[keep]
    xyz = origin[None, :] + t_noisy[keep][:, None] * d
    points = np.empty((len(ray), 4), dtype=np.float32)
    points[:, :3] = xyz
    points[:, 3] = np.clip(intensity[keep], 0.0, 1.0)

    boxes = scene.boxes.astype(np.float32)
    num_points = points_in_boxes(points, boxes).sum(axis=0).astype(np.int64)
    frame = Frame(
        points=points,
        boxes=boxes,
        labels=scene.labels.copy(),
        name=f"sim-{seed}",
        num_points=num_points,
        canonical_from_sensor=np.eye(4),
    )
    return SimResult(frame, scene, sensor, owner, ray, t, hits)


def simulate_frame(seed: int, cfg: SimConfig = SimConfig()) -> Frame:
    """One simulated, labelled LiDAR frame: points [N, 4] float32 (x, y, z, intensity), boxes [M, 7]."""
    return simulate(seed, cfg).frame


class SimDataset:
    """A fixed-size split of simulated frames: frame i of a split is ``simulate_frame(base + i, cfg)``.

    Seed ranges: train [0, 1e6), val [1e6, 2e6), test [2e6, 3e6), so splits never share a frame.
    """

    def __init__(self, split: Split, num_frames: int, cfg: SimConfig = SimConfig()):
        if split not in SPLIT_SEED_BASE:
            raise ValueError(f"split must be one of {sorted(SPLIT_SEED_BASE)}, got {split!r}")
        if not 0 <= num_frames <= SPLIT_SIZE:
            raise ValueError(f"num_frames must be in [0, {SPLIT_SIZE}], got {num_frames}")
        self.split = split
        self.num_frames = num_frames
        self.cfg = cfg

    def seed(self, i: int) -> int:
        """The seed of frame i."""
        if not 0 <= i < self.num_frames:
            raise IndexError(f"frame {i} out of range for a {self.split} split of {self.num_frames}")
        return SPLIT_SEED_BASE[self.split] + i

    def __len__(self) -> int:
        return self.num_frames

    def __getitem__(self, i: int) -> Frame:
        if i < 0:
            i += self.num_frames
        return simulate_frame(self.seed(i), self.cfg)
