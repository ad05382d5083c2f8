"""Scene layout of the synthetic world: road, sidewalks, labelled objects and unlabelled clutter.

A straight road runs through the sensor's position (along the ego heading with probability
``road_aligned_prob``), optionally crossed by a perpendicular road. Vehicles drive in lanes (aligned with
the lane direction), park at the road edge or stand in open lots; pedestrians walk on sidewalks or cross;
cyclists ride near the road edge. Buildings line the road behind the sidewalks; open sides get trees,
bushes and fences. Poles, signs, bins and parked trailers complete the clutter; ``SimConfig.street_clutter`` adds
porous hedges and shrubs, low walls, planters, cabinets and pillars along the road edges and vegetation clumps off
the road, drawn after everything else. Every footprint is placed by rejection sampling against all earlier
footprints (oriented rectangles in bird's-eye view), so nothing overlaps. Labels: the five CLASS_NAMES classes only; trailers and all other clutter are not labelled
(no box at all), which makes them hard negatives. Label boxes are ``LABEL_MARGIN_M`` looser than the
solids (sides and top).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fsd.sim import objects
from fsd.sim.config import SimConfig
from fsd.sim.ground import HeightField
from fsd.sim.primitives import PrimitiveBuilder, Primitives
from fsd.structures import CLASS_NAMES, wrap_angle

#: Label boxes are this much looser than the object's solids on each side and on top (like human labels),
#: so that surface points pushed outward by range noise still fall inside the box.
LABEL_MARGIN_M = 0.05

CAR, TRUCK, BUS, PEDESTRIAN, CYCLIST = (
    CLASS_NAMES.index(n) for n in ("car", "truck", "bus", "pedestrian", "cyclist")
)


def rect_corners(rects: np.ndarray) -> np.ndarray:
    """Corners [M, 4, 2] of BEV rectangles [M, 5] (cx, cy, length, width, yaw), counter-clockwise."""
    rects = np.asarray(rects, dtype=np.float64).reshape(-1, 5)
    c, s = np.cos(rects[:, 4]), np.sin(rects[:, 4])
    sx = np.array([0.5, -0.5, -0.5, 0.5])[None, :] * rects[:, 2:3]  # [M, 4]
    sy = np.array([0.5, 0.5, -0.5, -0.5])[None, :] * rects[:, 3:4]
    x = rects[:, 0:1] + c[:, None] * sx - s[:, None] * sy
    y = rects[:, 1:2] + s[:, None] * sx + c[:, None] * sy
    return np.stack([x, y], axis=-1)


def rects_overlap(rect: np.ndarray, others: np.ndarray) -> np.ndarray:
    """Whether one BEV rectangle [5] overlaps each of others [M, 5] (separating-axis test); [M] bool.

    Rectangles that only touch count as overlapping.
    """
    others = np.asarray(others, dtype=np.float64).reshape(-1, 5)
    result = np.zeros(len(others), dtype=bool)
    # Bounding circles first: only pairs whose circles meet need the exact test.
    reach = 0.5 * (np.hypot(rect[2], rect[3]) + np.hypot(others[:, 2], others[:, 3]))
    near = np.nonzero(np.hypot(others[:, 0] - rect[0], others[:, 1] - rect[1]) <= reach)[0]
    if len(near) == 0:
        return result
    others = others[near]
    a = rect_corners(rect)[0]  # [4, 2]
    b = rect_corners(others)  # [M, 4, 2]
    yaws = np.concatenate([np.full((len(others), 1), rect[4]), others[:, 4:5]], axis=1)  # [M, 2]
    axes = np.concatenate(
        [np.stack([np.cos(yaws), np.sin(yaws)], -1), np.stack([-np.sin(yaws), np.cos(yaws)], -1)], axis=1
    )  # [M, 4, 2]
    pa = np.einsum("kd,mad->mak", a, axes)  # [M, 4 axes, 4 corners]
    pb = np.einsum("mkd,mad->mak", b, axes)
    separated = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))  # [M, 4]
    result[near] = ~separated.any(axis=1)
    return result


@dataclass(frozen=True)
class Road:
    """Road layout in the road frame (u along the road, v to its left; sensor at u = v = 0).

    yaw: road direction in the sensor frame; v_c: lateral offset of the road's centre line; half_width:
    half the paved width; lanes and lane_width per direction; median: width between the directions;
    sidewalk: sidewalk width; cross_u / cross_half: the cross road's centre and half width (nan: none).
    """

    yaw: float
    v_c: float
    lanes: int
    lane_width: float
    median: float
    sidewalk: float
    cross_u: float
    cross_half: float
    asphalt: float
    concrete: float
    verge: tuple[float, float]
    marking: float

    @property
    def half_width(self) -> float:
        return self.lanes * self.lane_width + self.median / 2

    @property
    def has_cross(self) -> bool:
        return bool(np.isfinite(self.cross_u))

    def to_world(self, u, v) -> tuple[np.ndarray, np.ndarray]:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return c * np.asarray(u) - s * np.asarray(v), s * np.asarray(u) + c * np.asarray(v)

    def to_road(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return c * np.asarray(x) + s * np.asarray(y), -s * np.asarray(x) + c * np.asarray(y)

    def reflectivity(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground reflectivity [N] at xy [N]: asphalt with lane markings, concrete sidewalks, verges."""
        u, v = self.to_road(x, y)
        dv = v - self.v_c
        a = np.abs(dv)
        hw = self.half_width
        out = np.where(dv > 0, self.verge[0], self.verge[1])
        out = np.where(a <= hw + self.sidewalk, self.concrete, out)
        road = a <= hw
        if self.has_cross:
            cross = np.abs(u - self.cross_u) <= self.cross_half
            out = np.where(cross & (a > hw), self.asphalt, out)
        out = np.where(road, self.asphalt, out)
        mark = road & (np.abs(a - (hw - 0.3)) < 0.075)  # solid edge lines
        mark |= road & (np.abs(a - self.median / 2) < 0.075)  # centre / median lines
        inner = np.abs(a - self.median / 2)
        for i in range(1, self.lanes):
            mark |= road & (np.abs(inner - i * self.lane_width) < 0.075) & (np.mod(u, 9.0) < 3.0)
        if self.has_cross:
            mark &= np.abs(u - self.cross_u) > self.cross_half
        return np.where(mark, self.marking, out)


def sample_road(rng: np.random.Generator, cfg: SimConfig) -> Road:
    if rng.uniform() < cfg.road_aligned_prob:
        yaw = rng.normal(0.0, 0.04)
    else:
        yaw = rng.uniform(-np.pi, np.pi)
    lanes = int(rng.integers(1, 4))
    lane_width = rng.uniform(3.0, 3.7)
    median = rng.uniform(0.0, 3.0) if lanes >= 2 else 0.0
    ego_lane = int(rng.integers(0, lanes))
    has_cross = rng.uniform() < cfg.cross_road_prob
    r = cfg.scene_range_m
    return Road(
        yaw=float(yaw),
        v_c=float(median / 2 + (ego_lane + 0.5) * lane_width),
        lanes=lanes,
        lane_width=float(lane_width),
        median=float(median),
        sidewalk=float(rng.uniform(2.0, 5.0)),
        cross_u=float(rng.uniform(-0.7 * r, 0.7 * r)) if has_cross else float("nan"),
        cross_half=float(rng.uniform(3.5, 10.0)) if has_cross else 0.0,
        asphalt=float(rng.uniform(0.06, 0.18)),
        concrete=float(rng.uniform(0.2, 0.4)),
        verge=(float(rng.uniform(0.15, 0.5)), float(rng.uniform(0.15, 0.5))),
        marking=float(rng.uniform(0.5, 0.85)),
    )


@dataclass(frozen=True)
class Scene:
    """A simulated world: primitives, ground, road, and the labelled objects.

    boxes: [M, 7] float64 gravity-centre boxes; labels: [M] int64 into CLASS_NAMES; primitives whose
    owner is i belong to object i; footprints: [F, 5] every occupied BEV rectangle (objects, clutter, ego).
    """

    prims: Primitives
    ground: HeightField
    road: Road
    boxes: np.ndarray
    labels: np.ndarray
    footprints: np.ndarray


class _Layout:
    """Mutable placement state while a scene is built: occupied footprints and the primitive builder."""

    def __init__(self, rng: np.random.Generator, cfg: SimConfig, road: Road, ground: HeightField) -> None:
        self.rng, self.cfg, self.road, self.ground = rng, cfg, road, ground
        self.builder = PrimitiveBuilder()
        self.rects: list[tuple[float, float, float, float, float]] = [(0.0, 0.0, 5.0, 2.2, 0.0)]  # ego
        self.boxes: list[tuple[float, ...]] = []
        self.labels: list[int] = []

    def free(self, rect: tuple[float, float, float, float, float], margin: float) -> bool:
        if np.hypot(rect[0], rect[1]) > self.cfg.scene_range_m:
            return False
        grown = np.array([rect[0], rect[1], rect[2] + 2 * margin, rect[3] + 2 * margin, rect[4]])
        return not rects_overlap(grown, np.array(self.rects)).any()

    def base_height(self, x: float, y: float, ln: float, w: float, yaw: float) -> float:
        """Highest ground under a footprint (3 x 3 samples) plus a small clearance."""
        g = np.linspace(-0.5, 0.5, 3)
        su, sv = np.meshgrid(g * ln, g * w)
        c, s = np.cos(yaw), np.sin(yaw)
        return float(self.ground.height(x + c * su - s * sv, y + s * su + c * sv).max()) + 0.03

    def place(self, model: objects.Model, x: float, y: float, yaw: float, owner: int, margin: float) -> bool:
        """Put a model at (x, y, yaw) if its footprint is free; owner >= 0 labels it with that class."""
        (ln, w, h), parts = model
        rect = (x, y, ln, w, yaw)
        if not self.free(rect, margin):
            return False
        self.rects.append(rect)
        z0 = self.base_height(x, y, ln, w, yaw)
        obj = len(self.boxes) if owner >= 0 else -1
        self.add_parts(parts, x, y, z0, yaw, obj)
        if owner >= 0:
            m = LABEL_MARGIN_M
            lb, wb, hb = ln + 2 * m, w + 2 * m, h + m
            self.boxes.append((x, y, z0 + hb / 2, lb, wb, hb, float(wrap_angle(yaw))))
            self.labels.append(owner)
        return True

    def add_parts(self, parts: list, x: float, y: float, z0: float, yaw: float, obj: int) -> None:
        c, s = np.cos(yaw), np.sin(yaw)
        b = self.builder
        for part in parts:
            kind, px, py = part[0], part[1], part[2]
            wx, wy = x + c * px - s * py, y + s * px + c * py
            if kind == "box":  # an optional last element is the part's drop probability (glass)
                pz, hx, hy, hz, refl = part[3:8]
                b.box(wx, wy, z0 + pz, hx, hy, hz, yaw, refl, obj, *part[8:9])
            elif kind == "cyl":
                r, za, zb, refl = part[3:7]
                b.cylinder(wx, wy, r, z0 + za, z0 + zb, refl, obj, *part[7:8])
            else:
                pz, r, refl = part[3:6]
                b.sphere(wx, wy, z0 + pz, r, refl, obj, *part[6:7])

    def place_road(self, model: objects.Model, u: float, v: float, rel_yaw: float, owner: int, margin: float):
        x, y = self.road.to_world(u, v)
        return self.place(model, float(x), float(y), self.road.yaw + rel_yaw, owner, margin)


def _vehicle_pose(rng: np.random.Generator, road: Road, r: float, width: float, modes: dict[str, float]):
    """A road-frame pose (u, v, relative yaw, the mode drawn) for a vehicle in one of the modes lane/parked/cross/lot."""
    names = list(modes)
    p = np.array([modes[n] for n in names])
    mode = names[int(rng.choice(len(names), p=p / p.sum()))]
    hw, lw = road.half_width, road.lane_width
    if mode == "cross" and road.has_cross:
        lane = int(rng.integers(0, 2))
        side = rng.choice([-1.0, 1.0])
        u = road.cross_u + side * (lane + 0.5) * lw * 0.9
        v = road.v_c + rng.uniform(-r, r)
        return u, v, side * np.pi / 2 + rng.normal(0, 0.05), mode
    u = rng.uniform(-r, r)
    if mode == "parked":
        side = rng.choice([-1.0, 1.0])
        v = road.v_c + side * (hw - width / 2 - rng.uniform(0.1, 0.4))
        return u, v, (0.0 if side < 0 else np.pi) + rng.normal(0, 0.03), mode
    if mode == "lot":
        side = rng.choice([-1.0, 1.0])
        v = road.v_c + side * rng.uniform(hw + road.sidewalk + 3.0, hw + road.sidewalk + 30.0)
        return u, v, rng.uniform(-np.pi, np.pi), mode
    lane = int(rng.integers(0, road.lanes))
    side = rng.choice([-1.0, 1.0])  # -1: ego direction (right of centre), +1: oncoming
    v = road.v_c + side * (road.median / 2 + (lane + 0.5) * lw) + rng.normal(0, 0.25)
    return u, v, (0.0 if side < 0 else np.pi) + rng.normal(0, 0.04), "lane"


def _place_followers(
    lay: _Layout, length: float, u: float, v: float, rel_yaw: float, mode: str, amount: float, make
) -> None:
    """SimConfig.vehicle_variety: behind a placed vehicle, with probability 0.25 x amount, a car (make()) in the same
    lane and direction 1-4 m behind it (0.8-2 m bumper to bumper when parked), then the same behind that one, up
    to 4: queues at junctions and rows of parked cars. A follower that does not fit ends the queue."""
    rng = lay.rng
    for _ in range(4):
        if rng.uniform() >= 0.25 * amount:
            return
        model = make()
        gap = rng.uniform(0.8, 2.0) if mode == "parked" else rng.uniform(1.0, 4.0)
        step = length / 2 + gap + model[0][0] / 2
        u, v = u - step * np.cos(rel_yaw), v - step * np.sin(rel_yaw)
        rel_yaw = rel_yaw + rng.normal(0, 0.03)
        if not lay.place_road(model, u, v, rel_yaw, CAR, 0.3):
            return
        length = model[0][0]


def _place_buildings(lay: _Layout, side: float) -> None:
    """A row of buildings behind one sidewalk, with random gaps, skipping the cross road."""
    rng, road, r = lay.rng, lay.road, lay.cfg.scene_range_m
    hw = road.half_width + road.sidewalk
    u = -r + rng.uniform(0, 10)
    while u < r:
        length = rng.uniform(8.0, 30.0)
        depth = rng.uniform(6.0, 20.0)
        setback = rng.uniform(*lay.cfg.building_setback_m)
        uc = u + length / 2
        u += length + rng.uniform(0.0, 12.0)
        if road.has_cross and abs(uc - road.cross_u) < road.cross_half + length / 2 + road.sidewalk:
            continue
        v = road.v_c + side * (hw + setback + depth / 2)
        height = rng.uniform(*lay.cfg.building_height_m)
        refl = rng.uniform(0.1, 0.6)
        parts = [objects._box(-length / 2, length / 2, -depth / 2, depth / 2, 0.0, height, refl)]
        if rng.uniform() < 0.3 and height > 6:  # a setback upper storey
            parts.append(
                objects._box(-length / 3, length / 3, -depth / 3, depth / 3, height, height + 4.0, refl)
            )
        if lay.cfg.structure_detail > 0:  # the same footprint and height, a detailed street face
            parts = _facade(rng, length, depth, height, refl, -side, lay.cfg.structure_detail)
        x, y = road.to_world(uc, v)
        lay.place(((length, depth, height + 4.0), parts), float(x), float(y), road.yaw, -1, 0.5)


def _facade(
    rng: np.random.Generator,
    length: float,
    depth: float,
    height: float,
    refl: float,
    front: float,
    amount: float,
) -> list:
    """A building whose street face (local y = front * depth / 2) has what real facades show a LiDAR.

    Recessed windows behind piers and floor bands (the glass loses most returns), a ground floor that is a
    shop front set back behind the upper floors (often on pillars, an arcade) and, on some buildings,
    balconies with railings. Bays are separate parts so each primitive stays small for the ray culling. The
    body keeps the plain building's footprint: everything lies within [-length/2, length/2] x [-depth/2,
    depth/2] x [0, height].
    """
    floor_h = rng.uniform(2.9, 3.8)
    floors = max(int(height // floor_h), 1)  # the top floor takes what is left over
    bay = rng.uniform(2.5, 4.5)
    bays = max(int(round(length / bay)), 1)
    bay = length / bays
    pier = rng.uniform(0.3, 0.45) * bay
    band = rng.uniform(0.5, 1.1)  # the solid band under each floor's windows
    recess = rng.uniform(0.15, 0.4)  # window glass behind the facade plane
    balcony = rng.uniform() < 0.35 * amount and floors >= 2
    bal_d = rng.uniform(0.9, 1.6) if balcony else 0.0
    shop = rng.uniform() < 0.6 * amount and floors >= 2
    shop_d = rng.uniform(0.5, 3.0) if shop else 0.0
    glass_refl, glass_drop = rng.uniform(0.05, 0.2), rng.uniform(0.5, 0.95)
    wall = float(np.clip(refl + rng.normal(0.0, 0.05), 0.05, 0.8))

    def y_span(d0: float, d1: float) -> tuple[float, float]:
        """Local y extent of a layer d0..d1 metres behind the street face (d0 < d1)."""
        a, b = front * (depth / 2 - d0), front * (depth / 2 - d1)
        return min(a, b), max(a, b)

    face = bal_d  # the facade plane: balconies stand in front of it, inside the footprint
    parts: list = []
    z_body = floor_h if shop else 0.0
    # the body behind the window glass, upper floors (or all floors when there is no shop front)
    y0, y1 = y_span(face + recess + 0.02, depth)
    parts.append(objects._box(-length / 2, length / 2, y0, y1, z_body, height, wall))
    y0, y1 = y_span(face + recess, face + recess + 0.02)
    parts.append(objects._box(-length / 2, length / 2, y0, y1, z_body, height, glass_refl, glass_drop))
    if shop:  # the ground floor: glass shop front set back, the upper floors over it
        y0, y1 = y_span(face + shop_d + 0.02, depth)
        parts.append(objects._box(-length / 2, length / 2, y0, y1, 0.0, floor_h, wall))
        y0, y1 = y_span(face + shop_d, face + shop_d + 0.02)
        parts.append(
            objects._box(-length / 2, length / 2, y0, y1, 0.3, floor_h - 0.3, glass_refl, glass_drop)
        )
        if rng.uniform() < 0.5:  # an arcade: pillars on the facade line carry the upper floors
            y0, y1 = y_span(face, face + 0.5)
            for i in range(bays + 1):
                x = -length / 2 + min(max(i * bay, 0.25), length - 0.25)
                parts.append(objects._box(x - 0.25, x + 0.25, y0, y1, 0.0, floor_h, wall))
    y0, y1 = y_span(face, face + recess)
    for i in range(bays):  # piers between the windows, floor bands under them
        x0 = -length / 2 + i * bay
        parts.append(objects._box(x0, x0 + pier, y0, y1, z_body, height, wall))
        for f in range(1 if shop else 0, floors):
            z = f * floor_h
            parts.append(objects._box(x0 + pier, x0 + bay, y0, y1, z, min(z + band, height), wall))
    if balcony:  # a slab and a railing in front of every other bay, on every floor above the ground
        rail_refl, rail_drop = (glass_refl, glass_drop) if rng.uniform() < 0.3 else (wall, 0.0)
        for i in range(int(rng.integers(0, 2)), bays, 2):
            x0, x1 = -length / 2 + i * bay + 0.1, -length / 2 + (i + 1) * bay - 0.1
            for f in range(1, floors):
                z = f * floor_h
                y0, y1 = y_span(0.0, bal_d)
                parts.append(objects._box(x0, x1, y0, y1, z - 0.15, z, wall))
                y0, y1 = y_span(0.0, 0.05)
                parts.append(objects._box(x0, x1, y0, y1, z, z + 1.0, rail_refl, rail_drop))
    return parts


def _tree(
    rng: np.random.Generator,
    porous: bool = False,
    trunk_m: tuple[float, float] = (1.5, 3.5),
    crown_m: tuple[float, float] = (1.0, 2.5),
) -> objects.Model:
    """A tree: a trunk (height in trunk_m) and a crown (radius in crown_m) of a few solid spheres, or (porous) a
    crown that rays partly pass through: branches and small leaf clumps scattered through an ellipsoid, as real
    crowns return."""
    trunk_r, trunk_h = rng.uniform(0.12, 0.3), rng.uniform(*trunk_m)
    crown = rng.uniform(*crown_m)
    parts: list = [("cyl", 0.0, 0.0, trunk_r, 0.0, trunk_h + 0.5, rng.uniform(0.2, 0.4))]
    leaf = rng.uniform(0.3, 0.7)
    if porous:
        crown_h = crown * rng.uniform(1.6, 2.6)
        for _ in range(int(rng.integers(2, 5))):  # main branches up into the crown
            a = rng.uniform(-np.pi, np.pi)
            reach = rng.uniform(0.2, 0.6) * crown
            parts.append(
                ("cyl", reach * np.cos(a), reach * np.sin(a), 0.06, trunk_h, trunk_h + 0.6 * crown_h, 0.3)
            )
        n = int(np.clip(crown * crown * crown_h * rng.uniform(3.0, 8.0), 20, 220))
        while len(parts) < n:
            q = rng.uniform(-1.0, 1.0, 3)
            if float(q @ q) > 1.0:
                continue
            r = rng.uniform(0.08, 0.25)
            parts.append(("sph", q[0] * crown, q[1] * crown, trunk_h + crown_h / 2 * (1 + q[2]), r, leaf))
        return (2 * crown + 0.5, 2 * crown + 0.5, trunk_h + crown_h + 0.3), parts
    for _ in range(int(rng.integers(3, 8))):
        rr = crown * rng.uniform(0.5, 0.9)
        off = rng.uniform(-1, 1, 2) * (crown - rr)
        parts.append(("sph", off[0], off[1], trunk_h + crown + rng.uniform(-0.5, 0.5) * crown, rr, leaf))
    return (2 * crown, 2 * crown, trunk_h + 2.5 * crown), parts


def _place_street_trees(lay: _Layout, amount: float) -> None:
    """SimConfig.street_trees: a row of trees along both sidewalks, crowns 1.5-3.5 m in radius from 2.5-4.5 m
    up, spreading over the sidewalk and at most 0.5 m over the road (tall vehicles park at the curb). The
    crowns are porous (branches and leaf clumps: nothing hangs below the crown's base, so pedestrians walk
    under them), and only the trunk claims ground; the cross road's mouth stays clear."""
    rng, road, r = lay.rng, lay.road, lay.cfg.scene_range_m
    hw = road.half_width
    for side in (-1.0, 1.0):
        u = -r + rng.uniform(0, 10)
        while u < r:
            (size, _, h), parts = _tree(rng, True, (2.5, 4.5), (1.5, 3.5))
            crown = (size - 0.5) / 2
            v = road.v_c + side * (hw + max(0.6, crown - 0.5))
            if not (road.has_cross and abs(u - road.cross_u) < road.cross_half + crown):
                lay.place_road(((0.8, 0.8, h), parts), u, v, 0.0, -1, 0.1)
            u += rng.uniform(7.0, 16.0) / amount


def _place_pedestrian_groups(lay: _Layout, amount: float) -> None:
    """SimConfig.pedestrian_variety: groups of 2-4 pedestrians on a sidewalk, side by side across it (0.6-1.0 m
    apart) or one behind another along it (0.8-1.4 m), facing about the same way; and pedestrians standing or
    walking at the sidewalk's outer edge, in front of the buildings and against a facade that stands that close
    (a spot that overlaps a building is skipped). Both are the cases a per-point grouping finds hardest:
    neighbours whose votes must not merge, and people whose points touch a wall's."""
    rng, road, r = lay.rng, lay.road, lay.cfg.scene_range_m
    hw, sw = road.half_width, road.sidewalk
    for _ in range(int(rng.poisson(2.0 * amount))):
        side = rng.choice([-1.0, 1.0])
        u, v = rng.uniform(-r, r), road.v_c + side * (hw + rng.uniform(0.4, 0.4 + sw / 3))
        yaw = rng.choice([0.0, np.pi]) + rng.normal(0, 0.2)
        across = rng.uniform() < 0.5
        gap = rng.uniform(0.6, 1.0) if across else rng.uniform(0.8, 1.4)
        for k in range(int(rng.integers(2, 5))):  # across: from the curb towards the buildings
            du, dv = (rng.normal(0, 0.1), side * k * gap) if across else (k * gap, rng.normal(0, 0.1))
            lay.place_road(
                objects.pedestrian(rng, True), u + du, v + dv, yaw + rng.normal(0, 0.2), PEDESTRIAN, 0.02
            )
    for _ in range(int(rng.poisson(2.0 * amount))):
        side = rng.choice([-1.0, 1.0])
        u, v = rng.uniform(-r, r), road.v_c + side * (hw + sw + rng.uniform(-0.4, 0.8))
        yaw = rng.choice([0.0, np.pi]) + rng.normal(0, 0.3) if rng.uniform() < 0.6 else side * np.pi / 2
        lay.place_road(objects.pedestrian(rng, True), u, v, yaw, PEDESTRIAN, 0.05)


def _bush(rng: np.random.Generator) -> objects.Model:
    size = rng.uniform(0.6, 2.5)
    parts: list = []
    leaf = rng.uniform(0.3, 0.7)
    for _ in range(int(rng.integers(2, 6))):
        rr = rng.uniform(0.25, 0.5) * size
        off = rng.uniform(-1, 1, 2) * (size / 2 - rr)
        parts.append(("sph", off[0], off[1], rr * rng.uniform(0.4, 0.9), rr, leaf))
    return (size, size, size), parts


def _pole(rng: np.random.Generator) -> objects.Model:
    r, h = rng.uniform(0.06, 0.2), rng.uniform(3.0, 9.0)
    parts: list = [("cyl", 0.0, 0.0, r, 0.0, h, rng.uniform(0.2, 0.5))]
    size = 2 * r
    if rng.uniform() < 0.4:  # a retro-reflective sign
        sw = rng.uniform(0.5, 0.9)
        z = rng.uniform(2.0, min(3.0, h - 0.5))
        parts.append(objects._box(r, r + 0.05, -sw / 2, sw / 2, z, z + sw, 0.9))
        size = 2 * r + 2 * sw
    return (size, size, h), parts


def _fence(rng: np.random.Generator, length: float) -> objects.Model:
    t, h = rng.uniform(0.05, 0.3), rng.uniform(0.8, 2.5)
    return (length, t, h), [
        objects._box(-length / 2, length / 2, -t / 2, t / 2, 0.0, h, rng.uniform(0.1, 0.6))
    ]


def _place_open_side(lay: _Layout, side: float) -> None:
    """An open side: a fence along the sidewalk, a row of trees, scattered bushes and trees."""
    rng, road, r = lay.rng, lay.road, lay.cfg.scene_range_m
    edge = road.half_width + road.sidewalk
    if rng.uniform() < 0.5:
        u = -r
        v = road.v_c + side * (edge + 0.3)
        while u < r:  # segments <= 10 m keep the culling tight
            seg = rng.uniform(4.0, 10.0)
            lay.place_road(_fence(rng, seg), u + seg / 2, v, 0.0, -1, 0.05)
            u += seg + rng.uniform(0.0, 3.0)
    porous = lay.cfg.structure_detail > 0
    u = -r + rng.uniform(0, 10)
    while u < r:
        lay.place_road(_tree(rng, porous), u, road.v_c + side * (edge + rng.uniform(2.0, 5.0)), 0.0, -1, 0.2)
        u += rng.uniform(6.0, 20.0)
    for _ in range(int(r * rng.uniform(0.1, 0.3))):
        v = road.v_c + side * rng.uniform(edge + 3.0, r)
        model = _tree(rng, porous) if rng.uniform() < 0.5 else _bush(rng)
        lay.place_road(model, rng.uniform(-r, r), v, 0.0, -1, 0.2)


def _porous(rng: np.random.Generator, ln: float, w: float, h: float, round_: bool) -> objects.Model:
    """Vegetation that rays partly pass through: many small spheres scattered in a box or an ellipsoid.

    Real hedges and shrubs return a cloud of points spread through their volume, not one surface, which is
    the look of a sparse car at range; the base world's bushes are a few solid spheres.
    """
    leaf = rng.uniform(0.2, 0.7)
    n = int(np.clip(ln * h * rng.uniform(6.0, 14.0), 8, 160))
    parts: list = []
    while len(parts) < n:
        r = rng.uniform(0.06, 0.2)
        q = rng.uniform(-1.0, 1.0, 3)
        if round_ and float(q @ q) > 1.0:
            continue
        px, py = q[0] * max(ln / 2 - r, 0.0), q[1] * max(w / 2 - r, 0.0)
        pz = h / 2 + q[2] * max(h / 2 - r, 0.0)
        parts.append(("sph", px, py, pz, r, leaf))
    return (ln, w, h), parts


def _solid(rng: np.random.Generator, ln: float, w: float, h: float) -> objects.Model:
    """A plain box (low wall, planter, bin, cabinet) with its own reflectivity."""
    return (ln, w, h), [objects._box(-ln / 2, ln / 2, -w / 2, w / 2, 0.0, h, rng.uniform(0.05, 0.6))]


def _clutter_item(rng: np.random.Generator) -> tuple[objects.Model, float]:
    """One street-side item and its yaw relative to the road (most are aligned with it)."""
    kind = rng.uniform()
    if kind < 0.3:  # hedge
        return _porous(rng, rng.uniform(2.0, 10.0), rng.uniform(0.6, 1.5), rng.uniform(0.8, 2.0), False), 0.0
    if kind < 0.45:  # shrub or small tree crown near the ground, any orientation
        d = rng.uniform(1.0, 4.0)
        shrub = _porous(rng, d, d * rng.uniform(0.6, 1.0), rng.uniform(0.8, 2.5), True)
        return shrub, rng.uniform(-np.pi, np.pi)
    if kind < 0.65:  # low wall
        return _solid(rng, rng.uniform(2.0, 8.0), rng.uniform(0.2, 0.5), rng.uniform(0.4, 1.3)), 0.0
    if kind < 0.85:  # planter, bin, cabinet: smaller than a car (car-sized plain boxes taught cars away)
        return _solid(rng, rng.uniform(0.6, 2.0), rng.uniform(0.4, 1.0), rng.uniform(0.6, 1.6)), 0.0
    # a pair of pillars (an arcade or a gate)
    gap, side, h = rng.uniform(2.5, 5.0), rng.uniform(0.3, 0.7), rng.uniform(2.5, 4.5)
    refl = rng.uniform(0.1, 0.6)
    ln = gap + 2 * side
    pillars = [
        objects._box(-ln / 2, -ln / 2 + side, -side / 2, side / 2, 0.0, h, refl),
        objects._box(ln / 2 - side, ln / 2, -side / 2, side / 2, 0.0, h, refl),
    ]
    return ((ln, side, h), pillars), 0.0


def _place_street_clutter(lay: _Layout, amount: float) -> None:
    """SimConfig.street_clutter: items along both road edges (in front of facades, in gaps, on open sides) and
    vegetation blobs scattered off the road. Drawn after everything else, so the base world is unchanged; every
    item is an unlabelled hard negative."""
    rng, road, r = lay.rng, lay.road, lay.cfg.scene_range_m
    edge = road.half_width + road.sidewalk
    for side in (-1.0, 1.0):
        u = -r + rng.uniform(0.0, 10.0)
        while u < r:
            model, rel_yaw = _clutter_item(rng)
            for _ in range(3):  # in front of a facade, in a gap, or at the back of the sidewalk
                v = road.v_c + side * (edge + rng.uniform(-1.0, 3.0) + model[0][1] / 2)
                if lay.place_road(model, u, v, rel_yaw, -1, 0.1):
                    break
            u += rng.uniform(3.0, 12.0) / amount
    for _ in range(int(r * rng.uniform(0.1, 0.3) * amount)):
        d = rng.uniform(1.0, 5.0)
        model = _porous(rng, d, d * rng.uniform(0.5, 1.0), rng.uniform(0.8, 3.0), True)
        for _ in range(3):
            v = road.v_c + rng.choice([-1.0, 1.0]) * rng.uniform(edge + 3.0, r)
            if lay.place_road(model, rng.uniform(-r, r), v, rng.uniform(-np.pi, np.pi), -1, 0.2):
                break


def build_scene(rng: np.random.Generator, cfg: SimConfig) -> Scene:
    """Lay out one world under the generator: road, buildings, objects, then clutter."""
    ground = HeightField.sample(rng, cfg)
    road = sample_road(rng, cfg)
    lay = _Layout(rng, cfg, road, ground)
    r = cfg.scene_range_m
    sides = [s for s in (-1.0, 1.0) if rng.uniform() < cfg.building_prob]
    for side in sides:
        _place_buildings(lay, side)
    open_sides = [s for s in (-1.0, 1.0) if s not in sides]
    if cfg.street_trees > 0:  # drawn after the buildings, before anything else claims the sidewalks
        _place_street_trees(lay, cfg.street_trees)
    lot = 0.1 if open_sides else 0.0
    hw, sw = road.half_width, road.sidewalk

    def count(rng_range: tuple[int, int]) -> int:
        return int(rng.integers(rng_range[0], rng_range[1] + 1))

    def glass() -> float:
        """Share of a vehicle's window returns that are lost (drawn only with structure detail on)."""
        return float(rng.uniform(0.3, 0.8)) if cfg.structure_detail > 0 else 0.0

    tries = 25
    vv = cfg.vehicle_variety
    plan = [
        (
            CAR,
            count(cfg.num_cars),
            lambda: objects.car(rng, glass(), vv > 0),
            dict(lane=0.55, parked=0.2, cross=0.15, lot=lot),
        ),
        (
            TRUCK,
            count(cfg.num_trucks),
            lambda: objects.truck(rng, vv > 0),
            dict(lane=0.7, parked=0.15, cross=0.15),
        ),
        (
            BUS,
            count(cfg.num_buses),
            lambda: objects.bus(rng, bool(rng.uniform() < cfg.articulated_bus_prob), glass()),
            dict(lane=0.75, parked=0.1, cross=0.15),
        ),
        (
            -1,
            count(cfg.num_trailers),
            lambda: objects.trailer(rng),
            dict(parked=0.7, lot=0.3 if lot else 0.0),
        ),
    ]
    for owner, n, make, modes in plan:
        if not road.has_cross:
            modes = {k: v for k, v in modes.items() if k != "cross"}
        for _ in range(n):
            model = make()
            for _ in range(tries):
                u, v, yaw, mode = _vehicle_pose(rng, road, r, model[0][1], modes)
                if lay.place_road(model, u, v, yaw, owner, 0.4):
                    if vv > 0 and owner >= 0 and mode != "lot":
                        _place_followers(
                            lay, model[0][0], u, v, yaw, mode, vv, lambda: objects.car(rng, glass(), True)
                        )
                    break
    variety = cfg.pedestrian_variety > 0
    for _ in range(count(cfg.num_pedestrians)):
        model = objects.pedestrian(rng, variety)
        for _ in range(tries):
            mode = rng.uniform()
            side = rng.choice([-1.0, 1.0])
            u = rng.uniform(-r, r)
            if mode < 0.75:  # on a sidewalk, walking along it (or idling)
                v = road.v_c + side * rng.uniform(hw + 0.5, hw + sw - 0.5)
                yaw = (
                    rng.choice([0.0, np.pi]) + rng.normal(0, 0.3)
                    if rng.uniform() < 0.7
                    else rng.uniform(-np.pi, np.pi)
                )
            elif mode < 0.9:  # crossing the road
                v = road.v_c + rng.uniform(-hw, hw)
                if road.has_cross and rng.uniform() < 0.5:
                    u = road.cross_u + side * rng.uniform(0, road.cross_half)
                yaw = side * np.pi / 2 + rng.normal(0, 0.2)
            else:  # anywhere off the road
                v = road.v_c + side * rng.uniform(hw + sw, hw + sw + 25.0)
                yaw = rng.uniform(-np.pi, np.pi)
            if lay.place_road(model, u, v, yaw, PEDESTRIAN, 0.15):
                break
    if variety:
        _place_pedestrian_groups(lay, cfg.pedestrian_variety)
    for _ in range(count(cfg.num_cyclists)):
        model = objects.cyclist(rng)
        for _ in range(tries):
            mode = rng.uniform()
            side = rng.choice([-1.0, 1.0])
            if mode < 0.65 or (mode < 0.85 and not road.has_cross):  # near the road edge, with traffic
                u, v = rng.uniform(-r, r), road.v_c + side * (hw - rng.uniform(0.5, 1.5))
                yaw = (0.0 if side < 0 else np.pi) + rng.normal(0, 0.08)
            elif mode < 0.85:  # on the cross road
                u = road.cross_u + side * rng.uniform(0.5, road.cross_half)
                v = road.v_c + rng.uniform(-r, r)
                yaw = side * np.pi / 2 + rng.normal(0, 0.08)
            else:  # on a sidewalk
                u, v = rng.uniform(-r, r), road.v_c + side * rng.uniform(hw + 0.5, hw + sw - 0.5)
                yaw = rng.choice([0.0, np.pi]) + rng.normal(0, 0.1)
            if lay.place_road(model, u, v, yaw, CYCLIST, 0.2):
                break

    # Street furniture along both sidewalks: poles and signs near the curb, bins.
    for side in (-1.0, 1.0):
        u = -r + rng.uniform(0, 20)
        while u < r:
            lay.place_road(_pole(rng), u, road.v_c + side * (hw + rng.uniform(0.3, 0.8)), 0.0, -1, 0.1)
            u += rng.uniform(15.0, 40.0)
        for _ in range(int(r * rng.uniform(0.0, 0.06))):
            size = rng.uniform(0.5, 1.2)
            bin_ = (
                (size, size, size * 1.2),
                [objects._box(-size / 2, size / 2, -size / 2, size / 2, 0, size * 1.2, 0.3)],
            )
            lay.place_road(bin_, rng.uniform(-r, r), road.v_c + side * (hw + sw - 0.5), 0.0, -1, 0.1)
    for side in open_sides:
        _place_open_side(lay, side)
    if cfg.street_clutter > 0:
        _place_street_clutter(lay, cfg.street_clutter)

    return Scene(
        prims=lay.builder.build(),
        ground=ground,
        road=road,
        boxes=np.array(lay.boxes, dtype=np.float64).reshape(-1, 7),
        labels=np.array(lay.labels, dtype=np.int64),
        footprints=np.array(lay.rects, dtype=np.float64).reshape(-1, 5),
    )
