"""Physical sanity of the simulated world: surfaces, occlusion, hollow large vehicles, ranges, counts."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.optimize import brentq
from sim_helpers import SMALL, inside_box_loop, primitive_sdf

from fsd.sim import SimConfig, simulate
from fsd.sim.ground import HeightField
from fsd.sim.primitives import intersect_boxes, intersect_cylinders, intersect_spheres
from fsd.sim.raycast import cast


def _surface_distance(res, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per point: distance to the nearest surface (primitive or ground) and the deepest penetration."""
    sdf = primitive_sdf(pts, res.scene.prims)  # [N, P]
    ground = pts[:, 2] - res.scene.ground.height(pts[:, 0], pts[:, 1])  # vertical distance, >= true distance
    nearest = np.minimum(np.abs(sdf).min(axis=1, initial=np.inf), np.abs(ground))
    depth = np.maximum(-sdf.min(axis=1, initial=np.inf), -ground)
    return nearest, depth


def test_clean_points_lie_on_surfaces_and_never_inside(clean_result):
    pts = clean_result.frame.points[:, :3].astype(np.float64)
    assert len(pts) > 5000
    nearest, depth = _surface_distance(clean_result, pts)
    assert nearest.max() < 2e-3  # float32 storage of coordinates up to 50 m
    assert depth.max() < 2e-3


def test_noisy_points_stay_within_noise_of_surfaces(noisy_result):
    pts = noisy_result.frame.points[:, :3].astype(np.float64)
    sigma = noisy_result.sensor.range_noise
    nearest, depth = _surface_distance(noisy_result, pts)
    assert nearest.max() < 6 * sigma + 2e-3
    assert depth.max() < 6 * sigma + 2e-3


def test_first_hit_nothing_between_sensor_and_point(clean_result):
    """Occlusion: samples along every ray before its hit are outside all solids and above the ground."""
    pts = clean_result.frame.points[:, :3].astype(np.float64)
    origin = clean_result.sensor.origin
    for frac in (0.2, 0.5, 0.8, 0.97, 0.995):
        q = origin + frac * (pts - origin)
        sdf = primitive_sdf(q, clean_result.scene.prims)
        assert sdf.min() > 0.0
        assert (q[:, 2] - clean_result.scene.ground.height(q[:, 0], q[:, 1])).min() > 0.0


def test_culling_matches_brute_force_cast(clean_result):
    """The culled ray cast equals testing every ray against every primitive."""
    sensor, scene = clean_result.sensor, clean_result.scene
    p, origin, dirs = scene.prims, sensor.origin, sensor.directions()
    best = scene.ground.intersect(origin, dirs, SMALL.max_range_m)
    n = len(dirs)
    for i in range(len(p.box_yaw)):
        t, _ = intersect_boxes(
            origin,
            dirs,
            np.repeat(p.box_center[i : i + 1], n, 0),
            np.repeat(p.box_half[i : i + 1], n, 0),
            np.full(n, p.box_yaw[i]),
        )
        best = np.minimum(best, t)
    for i in range(len(p.cyl_radius)):
        t, _ = intersect_cylinders(
            origin,
            dirs,
            np.repeat(p.cyl_center[i : i + 1], n, 0),
            np.full(n, p.cyl_radius[i]),
            np.repeat(p.cyl_z[i : i + 1], n, 0),
        )
        best = np.minimum(best, t)
    for i in range(len(p.sph_radius)):
        t, _ = intersect_spheres(
            origin, dirs, np.repeat(p.sph_center[i : i + 1], n, 0), np.full(n, p.sph_radius[i])
        )
        best = np.minimum(best, t)
    best[best > SMALL.max_range_m] = np.inf
    hits = cast(sensor, p, scene.ground, SMALL.max_range_m)
    np.testing.assert_array_equal(np.isfinite(hits.t), np.isfinite(best))
    fin = np.isfinite(best)
    np.testing.assert_allclose(hits.t[fin], best[fin], rtol=0, atol=1e-9)


def test_large_vehicle_centres_are_empty():
    """FSD's "center feature missing": no return within 0.9 m of a truck or bus gravity centre."""
    cfg = replace(SMALL, num_trucks=(3, 3), num_buses=(3, 3), articulated_bus_prob=0.5)
    seen = 0
    for seed in range(3):
        f = simulate(seed, cfg).frame
        big = f.boxes[f.boxes[:, 3] >= 8.0]
        seen += int((f.num_points[f.boxes[:, 3] >= 8.0] >= 20).sum())
        for b in big:
            d = np.linalg.norm(f.points[:, :3] - b[:3], axis=1)
            assert d.min() > 0.9
    assert seen >= 3  # the test saw well-observed large vehicles


def test_ranges_within_limits(noisy_result):
    r = np.linalg.norm(
        noisy_result.frame.points[:, :3].astype(np.float64) - noisy_result.sensor.origin, axis=1
    )
    assert r.max() <= SMALL.max_range_m + 1e-3
    assert r.min() >= SMALL.min_range_m - 1e-3


def test_ground_is_at_zero_near_the_sensor(noisy_result):
    f, res = noisy_result.frame, noisy_result
    assert res.scene.ground.height(np.zeros(1), np.zeros(1))[0] == pytest.approx(0.0, abs=1e-12)
    near = (res.owner == -2) & (np.hypot(f.points[:, 0], f.points[:, 1]) < 8.0)
    assert near.sum() > 100
    assert np.abs(f.points[near, 2]).max() < 0.4
    assert np.median(np.abs(f.points[near, 2])) < 0.15


def test_num_points_matches_a_loop_recount(noisy_result):
    f = noisy_result.frame
    recount = [int(inside_box_loop(f.points, b).sum()) for b in f.boxes]
    np.testing.assert_array_equal(f.num_points, recount)
    assert f.num_points.dtype == np.int64


def test_boxes_contain_their_objects_points(clean_result, noisy_result):
    for res, tol, min_frac in ((clean_result, 1e-3, 1.0), (noisy_result, 0.0, 0.9)):
        f = res.frame
        assert (res.owner >= 0).any()
        for i, box in enumerate(f.boxes):
            mine = f.points[res.owner == i]
            if len(mine) == 0:
                continue
            inside = inside_box_loop(mine, box, tol)
            assert inside.mean() >= min_frac, (i, inside.mean())
        # Primitives of every object lie within its box (so this holds for any sensor).
        p = res.scene.prims
        for i, box in enumerate(f.boxes):
            sel = p.box_owner == i
            corners = []
            for c, h, yaw in zip(p.box_center[sel], p.box_half[sel], p.box_yaw[sel], strict=True):
                for sx in (-1, 1):
                    for sy in (-1, 1):
                        for sz in (-1, 1):
                            off = np.array([sx * h[0], sy * h[1]])
                            rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
                            xy = c[:2] + rot @ off
                            corners.append([xy[0], xy[1], c[2] + sz * h[2]])
            if corners:
                assert inside_box_loop(np.array(corners), box, 2e-3).all()


def test_ground_intersection_matches_brentq():
    rng = np.random.default_rng(3)
    cfg = replace(SimConfig(), ground_amplitude_m=(0.5, 0.5), ground_wavelength_m=(30.0, 40.0))
    hf = HeightField.sample(rng, cfg)
    origin = np.array([0.0, 0.0, 1.7])
    el = np.deg2rad(rng.uniform(-25, -0.5, 60))
    az = rng.uniform(-np.pi, np.pi, 60)
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    t = hf.intersect(origin, dirs, 150.0)
    ts = np.linspace(0.0, 150.0, 3001)
    for d, ti in zip(dirs, t, strict=True):
        f = lambda s, d=d: origin[2] + s * d[2] - hf.height(s * d[0], s * d[1])  # noqa: E731
        below = np.nonzero(f(ts) <= 0)[0]
        if len(below) == 0:
            assert not np.isfinite(ti)
            continue
        k = below[0]
        ref = brentq(lambda s, f=f: float(f(s)), ts[k - 1], ts[k], xtol=1e-10)
        assert ti == pytest.approx(ref, abs=1e-4)
    assert np.isfinite(t).sum() > 30


def test_empty_scene_gives_only_ground_and_empty_labels():
    cfg = replace(
        SMALL,
        num_cars=(0, 0),
        num_trucks=(0, 0),
        num_buses=(0, 0),
        num_pedestrians=(0, 0),
        num_cyclists=(0, 0),
    )
    f = simulate(5, cfg).frame
    assert f.boxes.shape == (0, 7) and f.labels.shape == (0,) and f.num_points.shape == (0,)
    assert len(f.points) > 1000
