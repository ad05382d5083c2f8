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


def _mixed_pixels(
    rng: np.random.Generator,
    hits: RayHits,
    sensor: SensorSetup,
    ray: np.ndarray,
    t: np.ndarray,
    amount: float,
) -> np.ndarray:
    """Ranges t [N] of the rays ray [N], with mixed pixels: where a neighbouring azimuth column's ray of the
    same beam hits more than 0.3 m further away (a depth edge inside the beam's footprint), a share
    0.3 x amount of the returns lands between the two surfaces, as real sensors report a blend of both
    echoes. A neighbour that hits nothing (sky) blends nothing."""
    num_el, num_az = sensor.num_beams, sensor.azimuth_steps
    col, beam = ray // num_el, ray % num_el
    far = np.where(np.isfinite(hits.t), hits.t, -np.inf)
    t_nb = np.maximum(far[((col + 1) % num_az) * num_el + beam], far[((col - 1) % num_az) * num_el + beam])
    edge = t_nb - t > 0.3
    mixed = edge & (rng.uniform(size=len(t)) < min(0.3 * amount, 1.0))
    frac = rng.uniform(0.1, 0.9, size=len(t))
    return np.where(mixed, t + frac * (np.where(edge, t_nb, t) - t), t)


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
    t_out, inten = t_noisy[keep], intensity[keep]
    if cfg.structure_detail > 0:  # drawn after the base world's draws, which stay as they were
        t_out = _mixed_pixels(rng, hits, sensor, ray, t_out, cfg.structure_detail)
        # glass passes or mirrors most pulses: a third of those return nothing, the rest return from
        # behind the pane (a vehicle's seats 0.2-1.2 m in, a room 0.5-4 m in)
        passed = rng.uniform(size=len(ray)) < hits.drop[ray]
        lost = passed & (rng.uniform(size=len(ray)) < 0.35)
        behind = np.where(owner >= 0, rng.uniform(0.2, 1.2, len(ray)), rng.uniform(0.5, 4.0, len(ray)))
        t_out = np.where(passed, np.minimum(t_out + behind, cfg.max_range_m), t_out)
        sel = ~lost
        ray, t, d, owner, t_out, inten = ray[sel], t[sel], d[sel], owner[sel], t_out[sel], inten[sel]
        inten = np.where(passed[sel], inten * 0.5, inten)  # through glass, a weaker echo
    xyz = origin[None, :] + t_out[:, None] * d
    points = np.empty((len(ray), 4), dtype=np.float32)
    points[:, :3] = xyz
    points[:, 3] = np.clip(inten, 0.0, 1.0)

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
