"""Object models built from a few solid primitives, in the object's local frame.

Local frame: x along the heading, y left, z up, origin at the bottom centre of the label box. Every
builder draws its own dimensions and returns ``(l, w, h)`` plus parts that lie inside
[-l/2, l/2] x [-w/2, w/2] x [0, h]. Parts are tuples:
``("box", cx, cy, cz, hx, hy, hz, refl)``, ``("cyl", cx, cy, r, z0, z1, refl)``,
``("sph", cx, cy, cz, r, refl)``, each with an optional last element: the probability that a return from
the part is lost (glass; 0 when absent). Large vehicles are closed shells seen from outside, so a LiDAR never
returns points near their centres (FSD's "center feature missing").
"""

from __future__ import annotations

import numpy as np

Part = tuple
Model = tuple[tuple[float, float, float], list[Part]]


def _box(
    x0: float, x1: float, y0: float, y1: float, z0: float, z1: float, refl: float, drop: float = 0.0
) -> Part:
    """A box part from its extents; drop > 0 makes it glass (that share of its returns is lost)."""
    part = (
        "box",
        (x0 + x1) / 2,
        (y0 + y1) / 2,
        (z0 + z1) / 2,
        (x1 - x0) / 2,
        (y1 - y0) / 2,
        (z1 - z0) / 2,
        refl,
    )
    return part + (drop,) if drop > 0 else part


def _wheels(rng, xs, w: float, r: float, half_width: float) -> list[Part]:
    """Dark wheel boxes (radius r) at the given axle positions, flush with the vehicle sides."""
    refl = rng.uniform(0.03, 0.1)
    out = []
    for x in xs:
        for side in (-1.0, 1.0):
            y = side * (w / 2 - half_width)
            out.append(_box(x - r, x + r, y - half_width, y + half_width, 0.0, 2 * r, refl))
    return out


def car(rng: np.random.Generator, glass_drop: float = 0.0, variety: bool = False) -> Model:
    """Passenger car: lower body, glass cabin set back behind a hood, four wheels. l 3.8-5.2, w 1.6-2.0, h 1.4-1.8.

    glass_drop: share of the cabin's returns that are lost (real windows pass or mirror most pulses). With variety
    (SimConfig.vehicle_variety) one car in six is a van or large SUV: l 4.7-5.6, w 1.85-2.15, h 1.8-2.4, a short
    hood and a tall cabin reaching the back; variety off draws exactly as before."""
    if variety and rng.uniform() < 1 / 6:
        return _van(rng, glass_drop)
    ln, w, h = rng.uniform(3.8, 5.2), rng.uniform(1.6, 2.0), rng.uniform(1.4, 1.8)
    paint = rng.uniform(0.05, 0.8)
    clear = rng.uniform(0.15, 0.3)
    r = rng.uniform(0.3, 0.36)
    over = rng.uniform(0.75, 1.05)
    body_top = clear + (h - clear) * rng.uniform(0.42, 0.6)
    # the cabin sits behind the centre, as on real cars: a long hood in front, a short trunk (or none) behind,
    # so the front can be told from the back (the heading's direction is learnable)
    cab_x1 = ln / 2 - ln * rng.uniform(0.22, 0.32)  # windscreen base: the hood is 22-32% of the length
    cab_x0 = -ln / 2 + ln * rng.uniform(0.03, 0.18)  # rear window: hatchback to saloon trunk
    cab_hw = w / 2 * rng.uniform(0.85, 0.95)
    parts = [
        _box(-ln / 2, ln / 2, -w / 2, w / 2, clear, body_top, paint),
        _box(cab_x0, cab_x1, -cab_hw, cab_hw, body_top, h, rng.uniform(0.05, 0.25), glass_drop),
    ]
    parts += _wheels(rng, (ln / 2 - over, -ln / 2 + over), w, r, 0.11)
    return (ln, w, h), parts


def _van(rng: np.random.Generator, glass_drop: float) -> Model:
    """Van or large SUV (a car label): a body with a short hood and a tall cabin to the back, four wheels."""
    ln, w, h = rng.uniform(4.7, 5.6), rng.uniform(1.85, 2.15), rng.uniform(1.8, 2.4)
    paint = rng.uniform(0.05, 0.8)
    clear = rng.uniform(0.18, 0.3)
    r = rng.uniform(0.33, 0.4)
    body_top = clear + (h - clear) * rng.uniform(0.35, 0.5)
    cab_x1 = ln / 2 - ln * rng.uniform(0.1, 0.2)  # a short hood (none on a forward-control van)
    cab_hw = w / 2 * rng.uniform(0.92, 0.98)
    parts = [
        _box(-ln / 2, ln / 2, -w / 2, w / 2, clear, body_top, paint),
        _box(-ln / 2, cab_x1, -cab_hw, cab_hw, body_top, h, paint),
    ]
    if glass_drop > 0:  # the side windows: a glass band on the cabin's upper half
        parts.append(
            _box(-ln / 2 + 0.4, cab_x1, -cab_hw, cab_hw, (body_top + h) / 2, h - 0.1, 0.1, glass_drop)
        )
    parts += _wheels(rng, (ln / 2 - rng.uniform(0.8, 1.0), -ln / 2 + rng.uniform(0.8, 1.1)), w, r, 0.11)
    return (ln, w, h), parts


def truck(rng: np.random.Generator, variety: bool = False) -> Model:
    """Box truck: cab at the front, a hollow cargo box behind, wheels; l 8-12, w 2.3-2.6, h 3-4.

    With variety (SimConfig.vehicle_variety) half are medium trucks: l 5.5-8, w 2.1-2.5, h 2.6-3.6, a shorter cab;
    variety off draws exactly as before."""
    if variety and rng.uniform() < 0.5:
        ln, w, h = rng.uniform(5.5, 8.0), rng.uniform(2.1, 2.5), rng.uniform(2.6, 3.6)
        cab_len = rng.uniform(1.6, 2.2)
        cab_h = rng.uniform(2.2, min(3.0, h))
    else:
        ln, w, h = rng.uniform(8.0, 12.0), rng.uniform(2.3, 2.6), rng.uniform(3.0, 4.0)
        cab_len = rng.uniform(1.9, 2.5)
        cab_h = rng.uniform(2.6, min(3.3, h))
    gap = rng.uniform(0.2, 0.5)
    cargo_z0 = rng.uniform(0.9, 1.1)
    cab_hw = w / 2 * rng.uniform(0.92, 1.0)
    parts = [
        _box(ln / 2 - cab_len, ln / 2, -cab_hw, cab_hw, 0.5, cab_h, rng.uniform(0.2, 0.8)),
        _box(-ln / 2, ln / 2 - cab_len - gap, -w / 2, w / 2, cargo_z0, h, rng.uniform(0.2, 0.9)),
    ]
    r = 0.5
    axles: tuple[float, ...] = (ln / 2 - cab_len / 2, -ln / 2 + 1.2, -ln / 2 + 1.2 + 2 * r + 0.15)
    if ln < 8.0:  # a medium truck: one rear axle
        axles = (ln / 2 - cab_len / 2, -ln / 2 + 1.3)
    parts += _wheels(rng, axles, w, r, 0.15)
    return (ln, w, h), parts


def bus(rng: np.random.Generator, articulated: bool = False, glass_drop: float = 0.0) -> Model:
    """City bus (l 10-13) or articulated bus (16-18, two sections joined by bellows); w 2.45-2.6, h 3-3.6.

    Each section is a lower panel box plus a glass upper box over the same footprint, on wheels; glass_drop is
    the share of the glass's returns that are lost.
    """
    ln = rng.uniform(16.0, 18.0) if articulated else rng.uniform(10.0, 13.0)
    w, h = rng.uniform(2.45, 2.6), rng.uniform(3.0, 3.6)
    clear = rng.uniform(0.3, 0.4)
    belt = rng.uniform(1.0, 1.3)
    paint, glass = rng.uniform(0.2, 0.8), rng.uniform(0.05, 0.25)
    r = 0.5

    def section(x0: float, x1: float) -> list[Part]:
        return [
            _box(x0, x1, -w / 2, w / 2, clear, belt, paint),
            _box(x0, x1, -w / 2, w / 2, belt, h, glass, glass_drop),
        ]

    # the windscreen reaches lower than the side windows: a glass front face down to 0.5-0.7 m (front vs back)
    windscreen = _box(ln / 2 - 0.15, ln / 2, -w / 2, w / 2, rng.uniform(0.5, 0.7), h, glass, glass_drop)
    if not articulated:
        parts = section(-ln / 2, ln / 2 - 0.15) + [windscreen]
        parts += _wheels(rng, (ln / 2 - 2.5, -ln / 2 + 3.0), w, r, 0.15)
    else:
        joint = 1.0
        front = (ln - joint) * rng.uniform(0.5, 0.58)
        x_joint = ln / 2 - front
        parts = section(x_joint, ln / 2 - 0.15) + [windscreen] + section(-ln / 2, x_joint - joint)
        parts.append(
            _box(x_joint - joint, x_joint, -w / 2 + 0.1, w / 2 - 0.1, 0.5, h - 0.2, rng.uniform(0.05, 0.3))
        )
        parts += _wheels(rng, (ln / 2 - 2.5, x_joint + 0.8, -ln / 2 + 2.5), w, r, 0.15)
    return (ln, w, h), parts


def pedestrian(rng: np.random.Generator, variety: bool = False) -> Model:
    """Pedestrian: two legs and two arms (cylinders), a torso box and a head sphere.

    l 0.5-0.9 (stride), w 0.5-0.8, h 1.5-1.9. With variety (SimConfig.pedestrian_variety), one in six is a child
    (h 1.0-1.45) and the others span 1.5-1.95 m, and each may carry a backpack or a bag in one hand or hold a
    phone up; everything stays inside the (l, w, h) box, and variety off draws exactly as before.
    """
    ln, w, h = rng.uniform(0.5, 0.9), rng.uniform(0.5, 0.8), rng.uniform(1.5, 1.9)
    if variety:
        h = rng.uniform(1.0, 1.45) if rng.uniform() < 1 / 6 else rng.uniform(1.5, 1.95)
    cloth, skin = rng.uniform(0.1, 0.6), rng.uniform(0.2, 0.5)
    leg_r = rng.uniform(0.07, 0.1)
    hip, shoulder = 0.48 * h, 0.82 * h
    stride = rng.uniform(0.0, ln / 2 - leg_r - 0.02)
    head_r = rng.uniform(0.1, 0.12)
    torso_hx, torso_hy = rng.uniform(0.1, 0.14), min(w * 0.3, 0.2)
    arm_r = 0.045
    arm_y = min(torso_hy + arm_r + 0.01, w / 2 - arm_r)
    swing = rng.uniform(0.0, ln / 2 - arm_r - 0.02)
    parts: list[Part] = [
        ("cyl", stride, 0.09, leg_r, 0.0, hip, cloth),
        ("cyl", -stride, -0.09, leg_r, 0.0, hip, cloth),
        _box(-torso_hx, torso_hx, -torso_hy, torso_hy, hip, shoulder, cloth),
        ("cyl", -swing, arm_y, arm_r, 0.5 * h, shoulder, cloth),
        ("cyl", swing, -arm_y, arm_r, 0.5 * h, shoulder, cloth),
        ("cyl", 0.0, 0.0, 0.05, shoulder, h - 2 * head_r + 0.02, skin),
        ("sph", 0.0, 0.0, h - head_r, head_r, skin),
    ]
    if variety:
        carry = rng.uniform(0.1, 0.6)
        if rng.uniform() < 0.25:  # a backpack behind the torso
            depth = min(0.15, ln / 2 - torso_hx - 0.01)
            parts.append(_box(-torso_hx - depth, -torso_hx, -0.15, 0.15, 0.6 * h, 0.92 * shoulder, carry))
        if rng.uniform() < 0.2:  # a bag in one hand, beside the hip
            y0, y1 = arm_y - 0.04, min(arm_y + 0.1, w / 2 - 0.01)
            parts.append(_box(-0.15, 0.15, y0, y1, 0.3 * h, 0.48 * h, carry))
        elif rng.uniform() < 0.15:  # a forearm raised in front of the chest (a phone)
            parts.append(
                ("cyl", min(0.14, ln / 2 - arm_r - 0.01), arm_y * 0.6, arm_r, 0.62 * h, 0.8 * h, skin)
            )
    return (ln, w, h), parts


def cyclist(rng: np.random.Generator) -> Model:
    """Cyclist: two wheels and a frame (thin boxes), handlebar, and a rider (legs, torso, head).

    l 1.6-1.9, w 0.5-0.8, h 1.5-1.9.
    """
    ln, w, h = rng.uniform(1.6, 1.9), rng.uniform(0.5, 0.8), rng.uniform(1.5, 1.9)
    metal, cloth = rng.uniform(0.2, 0.6), rng.uniform(0.1, 0.6)
    wr = rng.uniform(0.3, 0.35)
    ax = ln / 2 - wr
    bar_z = rng.uniform(0.95, 1.1)
    seat_z = rng.uniform(0.85, 0.95)
    bar_hw = min(0.3, w / 2 - 0.01)
    head_r = rng.uniform(0.1, 0.12)
    torso_top = h - 2 * head_r - 0.02
    parts: list[Part] = [
        _box(ax - wr, ax + wr, -0.025, 0.025, 0.0, 2 * wr, 0.05),
        _box(-ax - wr, -ax + wr, -0.025, 0.025, 0.0, 2 * wr, 0.05),
        _box(-ax, ax, -0.03, 0.03, wr, seat_z, metal),
        _box(ax - 0.15, ax - 0.1, -bar_hw, bar_hw, bar_z - 0.04, bar_z, metal),
        ("cyl", 0.0, 0.1, 0.07, wr, seat_z, cloth),
        ("cyl", 0.05, -0.1, 0.07, wr, seat_z, cloth),
        _box(-0.3, 0.0, -0.18, 0.18, seat_z, torso_top, cloth),
        _box(0.0, ax - 0.15, -0.2, 0.2, torso_top - 0.25, torso_top - 0.15, cloth),
        ("sph", -0.05, 0.0, h - head_r, head_r, rng.uniform(0.2, 0.5)),
    ]
    return (ln, w, h), parts


def trailer(rng: np.random.Generator) -> Model:
    """Parked trailer: a cargo box on wheels with a low drawbar and no cab (unlabelled clutter)."""
    ln, w, h = rng.uniform(4.0, 12.0), rng.uniform(2.3, 2.5), rng.uniform(2.5, 3.5)
    bar = 1.2
    parts = [
        _box(-ln / 2, ln / 2 - bar, -w / 2, w / 2, 1.0, h, rng.uniform(0.2, 0.9)),
        _box(ln / 2 - bar, ln / 2, -0.08, 0.08, 0.45, 0.6, 0.3),
    ]
    axle = -ln / 2 + min(2.0, (ln - bar) / 2)
    parts += _wheels(rng, (axle,), w, 0.45, 0.15)
    return (ln, w, h), parts
