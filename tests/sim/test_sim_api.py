"""The simulator's public API: determinism, splits, label format, sensor styles, presets."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from shapely.geometry import Polygon
from sim_helpers import SMALL

from fsd.sim import SimConfig, SimDataset, simulate, simulate_frame
from fsd.sim.scene import rect_corners, rects_overlap
from fsd.sim.sensors import sample_sensor
from fsd.structures import CLASS_NAMES

#: Label-size ranges of the issue (l, w, h), widened by the 5 cm label margin.
SIZES = {
    "car": ((3.8, 5.2), (1.6, 2.0), (1.4, 1.8)),
    "truck": ((8.0, 12.0), (2.3, 2.6), (3.0, 4.0)),
    "bus": ((10.0, 18.0), (2.45, 2.6), (3.0, 3.6)),
    "pedestrian": ((0.5, 0.9), (0.5, 0.8), (1.5, 1.9)),
    "cyclist": ((1.6, 1.9), (0.5, 0.8), (1.5, 1.9)),
}


def test_same_seed_same_bytes_and_different_seeds_differ():
    a, b, c = simulate_frame(3, SMALL), simulate_frame(3, SMALL), simulate_frame(4, SMALL)
    for name in ("points", "boxes", "labels", "num_points"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes()
    assert a.points.shape != c.points.shape or a.points.tobytes() != c.points.tobytes()
    assert a.boxes.tobytes() != c.boxes.tobytes()


def test_frame_format():
    f = simulate_frame(1, SMALL)
    assert f.points.dtype == np.float32 and f.points.ndim == 2 and f.points.shape[1] == 4
    assert f.boxes.dtype == np.float32 and f.boxes.shape[1] == 7
    assert f.labels.dtype == np.int64 and set(f.labels.tolist()) <= set(range(len(CLASS_NAMES)))
    assert f.points[:, 3].min() >= 0.0 and f.points[:, 3].max() <= 1.0
    assert np.all(f.boxes[:, 6] >= -np.pi) and np.all(f.boxes[:, 6] < np.pi)
    np.testing.assert_array_equal(f.canonical_from_sensor, np.eye(4))
    assert f.name == "sim-1"


def test_label_sizes_follow_the_class_ranges():
    seen = set()
    cfg = replace(SMALL, num_trucks=(2, 2), num_buses=(2, 2))
    for seed in range(3):
        f = simulate_frame(seed, cfg)
        for box, label in zip(f.boxes, f.labels, strict=True):
            name = CLASS_NAMES[label]
            seen.add(name)
            for value, (lo, hi), extra in zip(box[3:6], SIZES[name], (0.1, 0.1, 0.05), strict=True):
                assert lo - 1e-4 <= value <= hi + extra + 1e-4, (name, box)
    assert seen == set(CLASS_NAMES)


def test_footprints_never_overlap_shapely_oracle():
    res = simulate(2, SMALL)
    rects = res.scene.footprints
    polys = [Polygon(c) for c in rect_corners(rects)]
    for i in range(len(polys)):
        for j in range(i + 1, len(polys)):
            assert not polys[i].intersects(polys[j]) or polys[i].intersection(polys[j]).area < 1e-9, (i, j)


def test_rects_overlap_matches_shapely():
    rng = np.random.default_rng(0)
    rects = np.column_stack(
        [rng.uniform(-5, 5, (300, 2)), rng.uniform(0.3, 6, (300, 2)), rng.uniform(-np.pi, np.pi, 300)]
    )
    polys = [Polygon(c) for c in rect_corners(rects)]
    got = rects_overlap(rects[0], rects[1:])
    want = [polys[0].intersects(p) for p in polys[1:]]
    np.testing.assert_array_equal(got, want)
    assert rects_overlap(rects[0], np.zeros((0, 5))).shape == (0,)


@pytest.mark.parametrize(
    "style, beams, lo, hi",
    [
        ("vlp32", 32, -25, 15),
        ("hdl64", 64, -24.9, 2),
        ("os128", 128, -25, 15),
        ("hdl32", 32, -30.67, 10.67),
        ("vlp32x2", 64, -25, 15.17),
    ],
)
def test_sensor_presets(style, beams, lo, hi):
    s = sample_sensor(np.random.default_rng(0), SimConfig().with_sensor(style))
    assert s.style == style and s.num_beams == beams
    el = np.rad2deg(s.elevations)
    assert np.all(np.diff(el) > 0)
    assert el.min() == pytest.approx(lo, abs=0.2) and el.max() == pytest.approx(hi, abs=0.2)
    assert 1.6 <= s.mount_height <= 2.0


def test_inverted_twin_lidar_looks_up_to_25_degrees_and_keeps_the_draws():
    """The Argoverse rig: the lower VLP-32C upside down, so the 64 beams span -25..+25 deg; the stacked
    default and every random draw (mount, resolution, return model) stay as they were."""
    stacked = SimConfig().with_sensor("vlp32x2")
    inverted = replace(stacked, twin_lidar="inverted")
    a, b = (sample_sensor(np.random.default_rng(3), c) for c in (stacked, inverted))
    el = np.rad2deg(b.elevations)
    assert b.num_beams == 64 and np.all(np.diff(el) > 0)
    assert el.min() == pytest.approx(-25, abs=0.2) and el.max() == pytest.approx(25.17, abs=0.2)
    assert (el > 2).sum() == 21 and (np.rad2deg(a.elevations) > 2).sum() == 12  # beams that see high up
    assert (a.mount_height, a.azimuth_steps, a.azimuth_offset) == (
        b.mount_height,
        b.azimuth_steps,
        b.azimuth_offset,
    )
    hi = [float((simulate(s, replace(SMALL, sensor="vlp32x2", twin_lidar=t)).frame.points[:, 2] > 2).mean())
          for t in ("stacked", "inverted") for s in (1, 2)]  # fmt: skip
    assert hi[2] + hi[3] > hi[0] + hi[1]  # more returns from high structure
    with pytest.raises(ValueError, match="twin_lidar"):
        sample_sensor(np.random.default_rng(0), replace(stacked, twin_lidar="sideways"))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="twin_lidar"):  # checked whatever the style
        sample_sensor(np.random.default_rng(0), SimConfig(twin_lidar="sideways"))  # type: ignore[arg-type]


def test_random_sensor_varies_across_seeds():
    styles = {sample_sensor(np.random.default_rng(i), SimConfig()).style for i in range(40)}
    heights = {round(sample_sensor(np.random.default_rng(i), SimConfig()).mount_height, 3) for i in range(10)}
    assert styles == {"vlp32", "hdl64", "os128", "hdl32"}
    assert len(heights) == 10


def test_five_style_probs_draw_the_twin_vlp32_and_four_keep_the_old_draws():
    four = [sample_sensor(np.random.default_rng(i), SimConfig()) for i in range(40)]
    five = SimConfig(style_probs=(0.3, 0.3, 0.2, 0.2, 0.0))
    assert [sample_sensor(np.random.default_rng(i), five).style for i in range(40)] == [s.style for s in four]
    twin = SimConfig(style_probs=(0.0, 0.0, 0.0, 0.0, 1.0))
    assert sample_sensor(np.random.default_rng(0), twin).style == "vlp32x2"
    with pytest.raises(ValueError, match="style_probs"):
        sample_sensor(np.random.default_rng(0), SimConfig(style_probs=(0.2,) * 6))


def test_native_preset_has_real_density_range_and_clutter():
    cfg = SimConfig.native()
    assert cfg.max_rays is None and cfg.max_range_m >= 120 and cfg.street_clutter > 0
    ped_points = []
    for seed in range(1, 4):
        f = simulate_frame(seed, replace(cfg, sensor="hdl64"))
        assert len(f.points) >= 80_000  # an HDL-64 sweep has 100-130k points (KITTI: about 120k)
        ped = (f.labels == CLASS_NAMES.index("pedestrian")) & (np.hypot(f.boxes[:, 0], f.boxes[:, 1]) < 25)
        ped_points += list(f.num_points[ped])
    assert len(ped_points) >= 3 and np.median(ped_points) >= 20  # the 45k-ray training preset gives about 12


def test_max_rays_caps_density():
    s = sample_sensor(np.random.default_rng(0), replace(SimConfig(), sensor="os128", max_rays=20_000))
    assert s.num_rays <= 20_000 + 128


def test_splits_are_disjoint_and_indexable():
    train, val, test = (SimDataset(s, 1000, SMALL) for s in ("train", "val", "test"))
    seeds = [{d.seed(i) for i in range(len(d))} for d in (train, val, test)]
    assert not (seeds[0] & seeds[1]) and not (seeds[1] & seeds[2]) and not (seeds[0] & seeds[2])
    assert len(train) == 1000
    assert val[0].name == "sim-1000000" and test[-1].name == "sim-2000999"
    with pytest.raises(IndexError):
        train[1000]
    with pytest.raises(ValueError):
        SimDataset("dev", 3)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        SimDataset("train", 1_000_001)
    assert len(SimDataset("val", 0)) == 0


def test_training_preset_is_small():
    cfg = SimConfig.training()
    for seed in range(2):
        f = simulate_frame(seed, cfg)
        assert 10_000 <= len(f.points) <= 45_000
        assert np.hypot(f.boxes[:, 0], f.boxes[:, 1]).max() <= cfg.scene_range_m
        assert (f.num_points >= 5).sum() >= 5


def _num_prims(scene) -> int:
    p = scene.prims
    return len(p.box_owner) + len(p.cyl_owner) + len(p.sph_owner)


def test_street_clutter_adds_unlabelled_hard_negatives_and_leaves_the_base_world_alone(capsys):
    base = simulate(5, SMALL)
    assert SMALL.street_clutter == 0.0
    again = simulate(5, replace(SMALL, street_clutter=0.0))
    assert base.frame.points.tobytes() == again.frame.points.tobytes()
    cluttered = simulate(5, replace(SMALL, street_clutter=1.0))
    # Drawn after everything else: the same labelled objects, more unlabelled primitives and footprints.
    np.testing.assert_array_equal(cluttered.frame.boxes, base.frame.boxes)
    np.testing.assert_array_equal(cluttered.frame.labels, base.frame.labels)
    extra = _num_prims(cluttered.scene) - _num_prims(base.scene)
    assert extra >= 100  # porous vegetation is many small spheres
    assert len(cluttered.scene.footprints) >= len(base.scene.footprints) + 10
    for kind in ("box_owner", "cyl_owner", "sph_owner"):
        before, after = getattr(base.scene.prims, kind), getattr(cluttered.scene.prims, kind)
        np.testing.assert_array_equal(after[: len(before)], before)
        assert (after[len(before) :] == -1).all(), kind
    # No clutter footprint overlaps another (labelled objects included).
    polys = [Polygon(c) for c in rect_corners(cluttered.scene.footprints)]
    for i in range(len(base.scene.footprints), len(polys)):
        for j in range(i):
            assert not polys[i].intersects(polys[j]) or polys[i].intersection(polys[j]).area < 1e-9, (i, j)
    # More of the cloud now comes from clutter above the ground.
    assert len(cluttered.frame.points) != len(base.frame.points)
    from fsd.cli import main

    capsys.readouterr()
    assert main(["train", "--street-clutter", "-1", "--steps", "1", "--out", "/nonexistent/never"]) == 2
    assert capsys.readouterr().err == "fsd train: --street-clutter -1.0: must be >= 0\n"


def test_structure_detail_is_off_by_default_and_adds_no_glass():
    """Off, the world has no glass; that its frames are the ones from before is guarded by the simulated
    test split's metrics pinned in tests/test_shipped_metrics.py."""
    assert SimConfig().structure_detail == 0.0 and SimConfig.native().structure_detail == 0.0
    base = simulate(7, SMALL)
    assert not base.hits.drop.any() and not base.scene.prims.box_drop.any()


def test_facades_keep_the_building_footprint_and_have_glass():
    from fsd.sim.scene import _facade

    rng = np.random.default_rng(3)
    for front in (-1.0, 1.0):
        for _ in range(20):
            length, depth, height = rng.uniform(8, 30), rng.uniform(6, 20), rng.uniform(3, 25)
            parts = _facade(rng, length, depth, height, 0.3, front, 1.0)
            assert all(p[0] == "box" for p in parts)
            c, h = np.array([p[1:4] for p in parts]), np.array([p[4:7] for p in parts])
            assert (np.abs(c[:, 0]) + h[:, 0] <= length / 2 + 1e-9).all()
            assert (np.abs(c[:, 1]) + h[:, 1] <= depth / 2 + 1e-9).all()
            assert (c[:, 2] - h[:, 2] >= -1e-9).all() and (c[:, 2] + h[:, 2] <= height + 1e-9).all()
            glass = [p for p in parts if len(p) == 9]
            assert glass and all(0 < p[8] < 1 for p in glass)
            # the glass stands behind the street face, which is the side at y = front * depth / 2
            assert all(front * p[2] < depth / 2 for p in glass)


def test_structure_detail_passes_loses_and_blends_returns():
    cfg = replace(SimConfig.native(), sensor="hdl64", structure_detail=1.0)
    passed = mixed = glass_kept = glass_hits = 0
    for seed in range(3):
        r = simulate(seed, cfg)
        sensor_xyz = r.sensor.origin
        rng_ = np.linalg.norm(r.frame.points[:, :3].astype(np.float64) - sensor_xyz, axis=1)
        off = np.abs(rng_ - r.range_clean)  # range noise is at most a few cm
        on_glass = r.hits.drop[r.ray_index] > 0
        passed += int((on_glass & (off > 0.15)).sum())  # returned from behind the pane
        mixed += int((~on_glass & (off > 0.15)).sum())  # blended at a depth edge
        glass_kept += int(on_glass.sum())
        glass_hits += int(((r.hits.drop > 0) & (r.hits.t >= cfg.min_range_m)).sum())
        assert (r.scene.prims.box_drop > 0).any()
    assert passed > 100 and mixed > 100
    assert glass_kept < 0.8 * glass_hits  # some of the pulses that hit glass come back from nowhere


def test_structure_detail_flag_takes_one_amount_or_one_per_world(capsys):
    from fsd.cli import main

    for bad, why in (
        ("-1", "one amount >= 0"),
        ("0,1", "one per world of --sim training (1)"),
        ("x", "expected"),
    ):
        capsys.readouterr()
        assert main(["train", "--structure-detail", bad, "--steps", "1", "--out", "/nonexistent/never"]) == 2
        assert why in capsys.readouterr().err, bad
    capsys.readouterr()
    argv = [
        "train",
        "--sim",
        "mixed",
        "--structure-detail",
        "0,1,1",
        "--steps",
        "1",
        "--out",
        "/nonexistent/n",
    ]
    assert main(argv) == 2 and "(2)" in capsys.readouterr().err
    argv[2], argv[4] = "training,training,native", "0,1"
    assert main(argv) == 2 and "of --sim training,training,native (3)" in capsys.readouterr().err
    argv[2] = "training,dense"
    assert main(argv) == 2 and "a comma-separated list of training and native" in capsys.readouterr().err
    for flag, bad, why in (
        ("--street-trees", "-1", "one amount >= 0"),
        ("--pedestrian-variety", "-0.5", "one amount >= 0"),
        ("--twin-lidar", "sideways", "stacked or inverted"),
        ("--twin-lidar", "stacked,inverted", "one per world of --sim training (1)"),
    ):
        assert main(["train", flag, bad, "--steps", "1", "--out", "/nonexistent/never"]) == 2
        assert why in capsys.readouterr().err, (flag, bad)


def test_street_trees_are_off_by_default_and_add_crowns_that_stay_out_of_labelled_boxes():
    """SimConfig.street_trees: rows of porous crowns along the sidewalks. Off by default (the pinned simulated
    metrics guard the base world); on, the crowns add many leaf clumps, and no clutter return falls inside a
    labelled box (crowns start above pedestrians and hang at most 0.5 m over the road)."""
    from fsd.sim.simulate import points_in_boxes

    assert SimConfig().street_trees == 0.0 and SimConfig.native().street_trees == 0.0
    assert SimConfig().building_height_m == (3.0, 25.0) and SimConfig().building_setback_m == (0.5, 6.0)
    base = replace(SimConfig.native(), structure_detail=1.0)
    spheres, stray = [], 0
    for trees in (0.0, 1.0):
        n = 0
        for seed in range(3):
            r = simulate(seed, replace(base, street_trees=trees))
            n += len(r.scene.prims.sph_radius)
            if trees:
                inside = points_in_boxes(r.frame.points, r.frame.boxes)  # [N, M]
                stray += int((inside & (r.owner[:, None] == -1)).sum())
        spheres.append(n)
    assert spheres[1] > 2 * spheres[0]
    assert stray <= 3  # a mixed pixel at a box's edge at most


def test_pedestrian_variety_is_off_by_default_and_adds_children_groups_and_carried_things_inside_the_boxes():
    """SimConfig.pedestrian_variety: off, the base world's pedestrians are 1.5-1.9 m adults far apart; on, there
    are more pedestrians, children among them, neighbours within 1.2 m (groups), and every return of a pedestrian
    (backpacks, bags and raised arms included) lies inside its labelled box."""
    from fsd.sim.simulate import points_in_boxes

    assert SimConfig().pedestrian_variety == 0.0 and SimConfig.native().pedestrian_variety == 0.0
    ped = CLASS_NAMES.index("pedestrian")
    stats = []
    for variety in (0.0, 1.0):
        heights, close, outside, owned = [], 0, 0, 0
        for seed in range(3):
            r = simulate(seed, replace(SimConfig.native(), pedestrian_variety=variety))
            is_ped = r.frame.labels == ped
            boxes = r.frame.boxes[is_ped]
            heights += list(boxes[:, 5])
            d = np.linalg.norm(boxes[:, None, :2] - boxes[None, :, :2], axis=2) + 9 * np.eye(len(boxes))
            close += int((d.min(axis=1) < 1.2).sum())
            if variety:
                inside = points_in_boxes(r.frame.points, r.frame.boxes)  # [N, M]
                for j in np.nonzero(is_ped)[0]:
                    mine = r.owner == j
                    owned += int(mine.sum())
                    outside += int((mine & ~inside[:, j]).sum())
        stats.append((len(heights), min(heights), close))
        if variety:
            assert owned > 1000 and outside <= 0.02 * owned, (outside, owned)  # range noise at the edges only
    (n_off, low_off, close_off), (n_on, low_on, close_on) = stats
    assert low_off > 1.5 and low_on < 1.45  # the label box adds a few cm above the head
    assert n_on > 1.5 * n_off and close_on >= close_off + 5


def test_vehicle_variety_is_off_by_default_and_adds_medium_trucks_vans_and_queues():
    """SimConfig.vehicle_variety: off, every truck is 8-12 m long and every car at most 5.2 m (plus the label
    margin), and the frames are those of the base world; on, there are medium trucks, vans, more cars, and cars
    right behind another car in the same direction (queues and parked rows), each return inside its box."""
    from fsd.sim.simulate import points_in_boxes

    assert SimConfig().vehicle_variety == 0.0 and SimConfig.native().vehicle_variety == 0.0
    base = simulate(0, SimConfig.native())
    off = simulate(0, replace(SimConfig.native(), vehicle_variety=0.0))
    assert np.array_equal(base.frame.points, off.frame.points)
    car, truck = CLASS_NAMES.index("car"), CLASS_NAMES.index("truck")
    stats = []
    for variety in (0.0, 1.0):
        trucks, cars, followers, outside, owned = [], [], 0, 0, 0
        for seed in range(4):
            r = simulate(seed, replace(SimConfig.native(), vehicle_variety=variety))
            b, lab = r.frame.boxes, r.frame.labels
            trucks += list(b[lab == truck, 3])
            c = b[lab == car]
            cars += list(c[:, 3])
            for i in range(
                len(c)
            ):  # another car whose centre lies 0.8-4.5 m beyond the two half-lengths, ahead
                d = c[:, :2] - c[i, :2]
                along = d @ np.array([np.cos(c[i, 6]), np.sin(c[i, 6])])
                across = d @ np.array([-np.sin(c[i, 6]), np.cos(c[i, 6])])
                gap = along - (c[i, 3] + c[:, 3]) / 2
                same_dir = np.cos(c[:, 6] - c[i, 6]) > 0.99
                followers += int(((gap > 0.7) & (gap < 4.5) & (np.abs(across) < 0.3) & same_dir).any())
            if variety:
                inside = points_in_boxes(r.frame.points, r.frame.boxes)
                for j in np.nonzero((lab == car) | (lab == truck))[0]:
                    mine = r.owner == j
                    owned += int(mine.sum())
                    outside += int((mine & ~inside[:, j]).sum())
        stats.append((trucks, cars, followers))
        if variety:
            assert owned > 1000 and outside <= 0.02 * owned, (outside, owned)
    (trucks_off, cars_off, follow_off), (trucks_on, cars_on, follow_on) = stats
    assert min(trucks_off) > 8.0 and max(cars_off) < 5.35
    assert min(trucks_on) < 8.0 and max(cars_on) > 5.35 and len(cars_on) > len(cars_off)
    assert follow_on >= follow_off + 4
