"""Small simulator configs and slow, obvious geometry oracles for the simulator tests.

A uniquely named module (not conftest) so test folders can be collected together.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from fsd.sim import SimConfig
from fsd.sim.primitives import Primitives

#: A small, fast world: 40 m scene, VLP-32C-like sensor at 1024 azimuth steps, crowded with objects.
SMALL = replace(
    SimConfig(),
    scene_range_m=40.0,
    max_range_m=50.0,
    sensor="vlp32",
    azimuth_steps=(1024, 1024),
    num_cars=(6, 8),
    num_trucks=(1, 2),
    num_buses=(1, 2),
    num_pedestrians=(4, 6),
    num_cyclists=(2, 3),
    num_trailers=(1, 1),
)


def primitive_sdf(points: np.ndarray, prims: Primitives) -> np.ndarray:
    """Signed distance [N, P] of points [N, 3] to every primitive (negative inside), by textbook formulas."""
    pts = np.asarray(points, dtype=np.float64)[:, :3]
    cols = []
    for c, h, yaw in zip(prims.box_center, prims.box_half, prims.box_yaw, strict=True):
        d = pts - c
        co, si = np.cos(yaw), np.sin(yaw)
        local = np.stack([co * d[:, 0] + si * d[:, 1], -si * d[:, 0] + co * d[:, 1], d[:, 2]], axis=1)
        q = np.abs(local) - h
        cols.append(np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0))
    for c, r, (z0, z1) in zip(prims.cyl_center, prims.cyl_radius, prims.cyl_z, strict=True):
        radial = np.hypot(pts[:, 0] - c[0], pts[:, 1] - c[1]) - r
        axial = np.abs(pts[:, 2] - (z0 + z1) / 2) - (z1 - z0) / 2
        q = np.stack([radial, axial], axis=1)
        cols.append(np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0))
    for c, r in zip(prims.sph_center, prims.sph_radius, strict=True):
        cols.append(np.linalg.norm(pts - c, axis=1) - r)
    if not cols:
        return np.zeros((len(pts), 0))
    return np.stack(cols, axis=1)


def inside_box_loop(points: np.ndarray, box: np.ndarray, tol: float = 0.0) -> np.ndarray:
    """Points [N, 3] inside one box (x, y, z, l, w, h, yaw), inclusive, by rotating each point in a loop."""
    x, y, z, ln, w, h, yaw = (float(v) for v in box)
    out = np.zeros(len(points), dtype=bool)
    for i, (px, py, pz) in enumerate(np.asarray(points, dtype=np.float64)[:, :3]):
        dx, dy = px - x, py - y
        lx = dx * np.cos(-yaw) - dy * np.sin(-yaw)
        ly = dx * np.sin(-yaw) + dy * np.cos(-yaw)
        out[i] = abs(lx) <= ln / 2 + tol and abs(ly) <= w / 2 + tol and abs(pz - z) <= h / 2 + tol
    return out
