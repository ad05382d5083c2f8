"""Solid primitives of the synthetic world and their ray intersections (first hit from outside).

Three kinds, all upright (rotation about z only): oriented boxes (slab test in the box frame), vertical
cylinders with flat caps (quadratic in xy plus cap planes) and spheres (quadratic). Every primitive
carries a material reflectivity in [0, 1], a ``drop`` probability (glass: the share of returns a hit on it
loses, 0 for opaque surfaces) and an ``owner``: the index of the labelled object it belongs to, or -1 for
unlabelled clutter. Kernels work on ray/primitive *pairs* so that culling can hand them
only the candidates; they return the hit distance ``t`` (inf for a miss) and the unit surface normal.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

_EPS = 1e-9


@dataclass(frozen=True)
class Primitives:
    """All solids of a scene, grouped by kind (float64 arrays, metres / radians).

    Boxes: box_center [B, 3] (geometric centre), box_half [B, 3] (half extents along the box's own x, y, z),
    box_yaw [B]. Cylinders: cyl_center [C, 2] (xy of the axis), cyl_radius [C], cyl_z [C, 2] (bottom, top).
    Spheres: sph_center [S, 3], sph_radius [S]. ``*_refl`` reflectivity, ``*_owner`` int64 object index,
    ``*_drop`` probability that a return from the surface is lost (glass; empty arrays mean 0 everywhere).
    """

    box_center: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    box_half: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    box_yaw: np.ndarray = field(default_factory=lambda: np.zeros(0))
    box_refl: np.ndarray = field(default_factory=lambda: np.zeros(0))
    box_owner: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    box_drop: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cyl_center: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    cyl_radius: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cyl_z: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    cyl_refl: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cyl_owner: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    cyl_drop: np.ndarray = field(default_factory=lambda: np.zeros(0))
    sph_center: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    sph_radius: np.ndarray = field(default_factory=lambda: np.zeros(0))
    sph_refl: np.ndarray = field(default_factory=lambda: np.zeros(0))
    sph_owner: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    sph_drop: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def num_primitives(self) -> int:
        return len(self.box_yaw) + len(self.cyl_radius) + len(self.sph_radius)

    def drop(self, kind: str) -> np.ndarray:
        """Drop probability [n] of every primitive of one kind ("box", "cyl", "sph"); zeros when none was set."""
        drop = getattr(self, f"{kind}_drop")
        n = len(getattr(self, f"{kind}_owner"))
        return drop if len(drop) == n else np.zeros(n)

    def bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Bounding cylinders of every primitive, boxes then cylinders then spheres.

        Returns cx [P], cy [P], r_xy [P] (radius of a bounding circle in xy), zmin [P], zmax [P].
        """
        box_r = np.hypot(self.box_half[:, 0], self.box_half[:, 1])
        cx = np.concatenate([self.box_center[:, 0], self.cyl_center[:, 0], self.sph_center[:, 0]])
        cy = np.concatenate([self.box_center[:, 1], self.cyl_center[:, 1], self.sph_center[:, 1]])
        r = np.concatenate([box_r, self.cyl_radius, self.sph_radius])
        zmin = np.concatenate(
            [
                self.box_center[:, 2] - self.box_half[:, 2],
                self.cyl_z[:, 0],
                self.sph_center[:, 2] - self.sph_radius,
            ]
        )
        zmax = np.concatenate(
            [
                self.box_center[:, 2] + self.box_half[:, 2],
                self.cyl_z[:, 1],
                self.sph_center[:, 2] + self.sph_radius,
            ]
        )
        return cx, cy, r, zmin, zmax


class PrimitiveBuilder:
    """Accumulates primitives in Python lists; :meth:`build` freezes them into :class:`Primitives`."""

    def __init__(self) -> None:
        self.boxes: list[tuple[float, ...]] = []
        self.cyls: list[tuple[float, ...]] = []
        self.sphs: list[tuple[float, ...]] = []

    def box(self, cx, cy, cz, hx, hy, hz, yaw, refl, owner, drop=0.0) -> None:
        """Add an oriented box by its geometric centre and half extents."""
        self.boxes.append((cx, cy, cz, hx, hy, hz, yaw, refl, owner, drop))

    def cylinder(self, cx, cy, radius, z0, z1, refl, owner, drop=0.0) -> None:
        """Add a vertical cylinder from z0 to z1."""
        self.cyls.append((cx, cy, radius, z0, z1, refl, owner, drop))

    def sphere(self, cx, cy, cz, radius, refl, owner, drop=0.0) -> None:
        self.sphs.append((cx, cy, cz, radius, refl, owner, drop))

    def build(self) -> Primitives:
        b = np.array(self.boxes, dtype=np.float64).reshape(-1, 10)
        c = np.array(self.cyls, dtype=np.float64).reshape(-1, 8)
        s = np.array(self.sphs, dtype=np.float64).reshape(-1, 7)
        return Primitives(
            box_center=b[:, 0:3].copy(),
            box_half=b[:, 3:6].copy(),
            box_yaw=b[:, 6].copy(),
            box_refl=b[:, 7].copy(),
            box_owner=b[:, 8].astype(np.int64),
            box_drop=b[:, 9].copy(),
            cyl_center=c[:, 0:2].copy(),
            cyl_radius=c[:, 2].copy(),
            cyl_z=c[:, 3:5].copy(),
            cyl_refl=c[:, 5].copy(),
            cyl_owner=c[:, 6].astype(np.int64),
            cyl_drop=c[:, 7].copy(),
            sph_center=s[:, 0:3].copy(),
            sph_radius=s[:, 3].copy(),
            sph_refl=s[:, 4].copy(),
            sph_owner=s[:, 5].astype(np.int64),
            sph_drop=s[:, 6].copy(),
        )


def _safe(d: np.ndarray) -> np.ndarray:
    """Direction components with exact zeros nudged so that 1/d is finite and keeps a sign."""
    return np.where(np.abs(d) < _EPS, _EPS, d)


def intersect_boxes(
    origin: np.ndarray, dirs: np.ndarray, center: np.ndarray, half: np.ndarray, yaw: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Slab test of rays against oriented boxes, one box per ray.

    origin: [3]; dirs: [P, 3] unit; center, half: [P, 3]; yaw: [P]. Returns t [P] (inf: miss) and
    normals [P, 3] (undefined where t is inf).
    """
    c, s = np.cos(yaw), np.sin(yaw)
    rel = origin[None, :] - center  # [P, 3]
    lo = np.stack(
        [c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], axis=1
    )  # [P, 3]
    ld = np.stack([c * dirs[:, 0] + s * dirs[:, 1], -s * dirs[:, 0] + c * dirs[:, 1], dirs[:, 2]], axis=1)
    inv = 1.0 / _safe(ld)  # [P, 3]
    t1 = (-half - lo) * inv
    t2 = (half - lo) * inv
    tmin = np.minimum(t1, t2)  # [P, 3]
    tnear = tmin.max(axis=1)  # [P]
    tfar = np.maximum(t1, t2).min(axis=1)  # [P]
    hit = (tnear <= tfar) & (tnear > 0.0)
    t = np.where(hit, tnear, np.inf)
    axis = tmin.argmax(axis=1)  # [P]
    rows = np.arange(len(t))
    local_n = np.zeros_like(lo)  # [P, 3]
    local_n[rows, axis] = -np.sign(ld[rows, axis])
    normals = np.stack(
        [c * local_n[:, 0] - s * local_n[:, 1], s * local_n[:, 0] + c * local_n[:, 1], local_n[:, 2]], axis=1
    )
    return t, normals


def intersect_cylinders(
    origin: np.ndarray, dirs: np.ndarray, center: np.ndarray, radius: np.ndarray, z: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rays against capped vertical cylinders, one per ray: side quadratic plus the two cap planes.

    origin: [3]; dirs: [P, 3]; center: [P, 2]; radius: [P]; z: [P, 2] (bottom, top).
    Returns t [P] (inf: miss) and normals [P, 3].
    """
    ox = origin[0] - center[:, 0]
    oy = origin[1] - center[:, 1]
    oz = origin[2]
    dx, dy, dz = dirs[:, 0], dirs[:, 1], dirs[:, 2]
    a = dx * dx + dy * dy
    b = 2.0 * (ox * dx + oy * dy)
    cc = ox * ox + oy * oy - radius * radius
    disc = b * b - 4.0 * a * cc
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * np.maximum(a, _EPS))
    z_side = oz + t_side * dz
    side_ok = (disc >= 0.0) & (a > _EPS) & (t_side > 0.0) & (z_side >= z[:, 0]) & (z_side <= z[:, 1])
    t_side = np.where(side_ok, t_side, np.inf)
    sdz = _safe(dz)
    cap_z = np.where(oz > z[:, 1], z[:, 1], z[:, 0])  # the cap facing the origin
    t_cap = (cap_z - oz) / sdz
    px, py = ox + t_cap * dx, oy + t_cap * dy
    cap_ok = (t_cap > 0.0) & (px * px + py * py <= radius * radius) & ((oz > z[:, 1]) | (oz < z[:, 0]))
    t_cap = np.where(cap_ok, t_cap, np.inf)
    use_cap = t_cap < t_side
    t = np.minimum(t_side, t_cap)
    hx, hy = ox + t_side * dx, oy + t_side * dy
    r = np.maximum(radius, _EPS)
    normals = np.stack(
        [
            np.where(use_cap, 0.0, np.nan_to_num(hx / r)),
            np.where(use_cap, 0.0, np.nan_to_num(hy / r)),
            np.where(use_cap, np.sign(oz - cap_z), 0.0),
        ],
        axis=1,
    )
    return t, normals


def intersect_spheres(
    origin: np.ndarray, dirs: np.ndarray, center: np.ndarray, radius: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rays against spheres, one per ray. Returns t [P] (inf: miss) and normals [P, 3]."""
    rel = origin[None, :] - center  # [P, 3]
    b = (rel * dirs).sum(axis=1)
    c = (rel * rel).sum(axis=1) - radius * radius
    disc = b * b - c
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    hit = (disc >= 0.0) & (t > 0.0)
    t = np.where(hit, t, np.inf)
    normals = (rel + np.where(hit, t, 0.0)[:, None] * dirs) / np.maximum(radius, _EPS)[:, None]
    return t, normals
