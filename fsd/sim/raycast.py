"""First-hit ray casting of a spinning LiDAR against primitives and the ground, culled per ray grid.

Rays form a grid (azimuth column x beam). Each primitive's bounding cylinder covers a contiguous band of
columns (its azimuth interval) and a contiguous band of beams (its elevation interval, beams sorted), so
the candidate pairs are a rectangle of the grid per primitive; only those pairs run the exact kernels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fsd.sim.ground import HeightField
from fsd.sim.primitives import Primitives, intersect_boxes, intersect_cylinders, intersect_spheres
from fsd.sim.sensors import SensorSetup

GROUND_OWNER = -2  # owner id of ground hits; -1 is unlabelled clutter, >= 0 a labelled object


@dataclass(frozen=True)
class RayHits:
    """First hits of every ray of a sensor grid (ray index = column * E + beam).

    t: [R] float64 range in metres (inf: no hit); normal: [R, 3] unit surface normals; refl: [R]
    reflectivity of the hit surface (nan on a ground hit: the caller shades the ground); owner: [R] int64
    (object index, -1 clutter, -2 ground, -3 no hit); drop: [R] probability that the return is lost (the
    hit surface's ``drop``: glass; 0 on the ground and on opaque surfaces).
    """

    t: np.ndarray
    normal: np.ndarray
    refl: np.ndarray
    owner: np.ndarray
    drop: np.ndarray


def candidate_pairs(
    sensor: SensorSetup, cx: np.ndarray, cy: np.ndarray, r_xy: np.ndarray, zmin: np.ndarray, zmax: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Ray/primitive pairs whose ray may hit the primitive's bounding cylinder.

    cx, cy, r_xy, zmin, zmax: [P] bounding cylinders. Returns prim_idx [Q] int64 and ray_idx [Q] int64.
    Conservative: one column and one beam of margin on each side.
    """
    num_az, num_el = sensor.azimuth_steps, sensor.num_beams
    step = 2 * np.pi / num_az
    h = sensor.mount_height
    dist = np.hypot(cx, cy)
    inside = dist <= r_xy + 1e-6
    rho_min = np.maximum(dist - r_xy, 1e-3)
    rho_max = dist + r_xy
    el_hi = np.arctan2(zmax - h, np.where(zmax > h, rho_min, rho_max))
    el_lo = np.arctan2(zmin - h, np.where(zmin < h, rho_min, rho_max))
    b0 = np.maximum(np.searchsorted(sensor.elevations, el_lo, side="left") - 1, 0)
    b1 = np.minimum(np.searchsorted(sensor.elevations, el_hi, side="right") + 1, num_el)
    nb = np.maximum(b1 - b0, 0)
    half = np.arcsin(np.clip(r_xy / np.maximum(dist, 1e-9), 0.0, 1.0))
    phi = np.arctan2(cy, cx)
    j0 = np.ceil((phi - half - sensor.azimuth_offset) / step).astype(np.int64) - 1
    j1 = np.floor((phi + half - sensor.azimuth_offset) / step).astype(np.int64) + 1
    na = j1 - j0 + 1
    full = inside | (na >= num_az)
    j0 = np.where(full, 0, j0)
    na = np.where(full, num_az, na)
    counts = na * nb  # [P]
    total = int(counts.sum())
    prim = np.repeat(np.arange(len(cx)), counts)  # [Q]
    start = np.cumsum(counts) - counts
    k = np.arange(total) - start[prim]
    nbp = nb[prim]
    col = (j0[prim] + k // nbp) % num_az
    beam = b0[prim] + k % nbp
    return prim, col * num_el + beam


def cast(sensor: SensorSetup, prims: Primitives, ground: HeightField, max_range: float) -> RayHits:
    """First hit of every ray of the sensor against the primitives and the ground, within max_range."""
    origin = sensor.origin
    dirs = sensor.directions()  # [R, 3]
    num_rays = len(dirs)
    best = np.full(num_rays, np.inf)
    normal = np.zeros((num_rays, 3))
    refl = np.full(num_rays, np.nan)
    owner = np.full(num_rays, -3, dtype=np.int64)
    drop = np.zeros(num_rays)

    t_ground = ground.intersect(origin, dirs, max_range)  # [R]
    np.minimum(best, t_ground, out=best)

    cx, cy, r_xy, zmin, zmax = prims.bounds()
    nbox, ncyl = len(prims.box_yaw), len(prims.cyl_radius)
    prim, ray = candidate_pairs(sensor, cx, cy, r_xy, zmin, zmax)
    results = []
    for lo, hi in ((0, nbox), (nbox, nbox + ncyl), (nbox + ncyl, prims.num_primitives)):
        sel = (prim >= lo) & (prim < hi)
        p, r = prim[sel] - lo, ray[sel]
        d = dirs[r]
        if lo == 0:
            t, n = intersect_boxes(origin, d, prims.box_center[p], prims.box_half[p], prims.box_yaw[p])
            rf, ow, dp = prims.box_refl[p], prims.box_owner[p], prims.drop("box")[p]
        elif lo == nbox:
            t, n = intersect_cylinders(origin, d, prims.cyl_center[p], prims.cyl_radius[p], prims.cyl_z[p])
            rf, ow, dp = prims.cyl_refl[p], prims.cyl_owner[p], prims.drop("cyl")[p]
        else:
            t, n = intersect_spheres(origin, d, prims.sph_center[p], prims.sph_radius[p])
            rf, ow, dp = prims.sph_refl[p], prims.sph_owner[p], prims.drop("sph")[p]
        hit = t < max_range
        results.append((r[hit], t[hit], n[hit], rf[hit], ow[hit], dp[hit]))
        np.minimum.at(best, r[hit], t[hit])

    for r, t, n, rf, ow, dp in results:
        win = t == best[r]
        normal[r[win]] = n[win]
        refl[r[win]] = rf[win]
        owner[r[win]] = ow[win]
        drop[r[win]] = dp[win]
    on_ground = (owner == -3) & np.isfinite(best) & (best == t_ground)
    owner[on_ground] = GROUND_OWNER
    best[best > max_range] = np.inf
    owner[~np.isfinite(best)] = -3
    drop[owner < -1] = 0.0
    return RayHits(t=best, normal=normal, refl=refl, owner=owner, drop=drop)
