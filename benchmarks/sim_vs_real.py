"""How simulated frames compare with real ones: the statistics behind the sim-to-real gap.

For the simulator's training preset (and --preset benchmark, or "native": the training preset without its
ray cap) and for each real set of the real-data folder (KITTI, nuScenes, AV2, AV1; all canonical frames;
--real-data DIR, else $FSD_REAL_DATA), prints per set: points per frame, the 99th percentile of the BEV range,
the share of points more than 2 m above the ground and of those less than 0.3 m above it (mostly the ground
itself), the median points on labelled objects 15-25 m away (vehicles and pedestrians; every labelled object
there, occluded ones included) and, with --checkpoint, the share of points the detector segments as foreground
(any class over its grouping threshold). Simulated presets take +EXTRA parts (EXTRAS) that switch on one change
of the world each.

    .venv/bin/python benchmarks/sim_vs_real.py [--sim-frames 20] [--checkpoint fsd/weights/cpu.pt] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from real_frames import SETS, load_sets  # noqa: E402

from fsd.structures import CLASS_NAMES, VEHICLE_CLASSES, Frame  # noqa: E402

VEHICLE_IDS = [CLASS_NAMES.index(c) for c in VEHICLE_CLASSES]
#: What a preset's +EXTRA parts change in its SimConfig.
EXTRAS: dict[str, dict[str, Any]] = {
    "detail": {"structure_detail": 1.0},
    "trees": {"street_trees": 1.0},
    "city": {"building_height_m": (5.0, 40.0), "building_setback_m": (0.3, 3.0)},
    "inverted": {"twin_lidar": "inverted"},
    "peds": {"pedestrian_variety": 1.0},
    "vehicles": {"vehicle_variety": 1.0},
}
PED = CLASS_NAMES.index("pedestrian")


def frame_stats(frames: list[Frame]) -> dict[str, Any]:
    """The statistics of a list of canonical frames."""
    counts, p99, high, low, veh, ped = [], [], [], [], [], []
    for f in frames:
        xyz = np.asarray(f.points[:, :3], np.float64)
        rng = np.hypot(xyz[:, 0], xyz[:, 1])
        counts.append(len(xyz))
        p99.append(float(np.percentile(rng, 99)) if len(rng) else 0.0)
        high.append(float((xyz[:, 2] > 2.0).mean()) if len(xyz) else 0.0)
        low.append(float((xyz[:, 2] < 0.3).mean()) if len(xyz) else 0.0)
        if f.num_points is None or not len(f.boxes):
            continue
        dist = np.hypot(f.boxes[:, 0], f.boxes[:, 1])
        mid = (dist >= 15) & (dist <= 25)
        veh += list(f.num_points[mid & np.isin(f.labels, VEHICLE_IDS)])
        ped += list(f.num_points[mid & (f.labels == PED)])
    return {
        "frames": len(frames),
        "points_per_frame": float(np.median(counts)) if counts else 0.0,
        "range_p99_m": float(np.median(p99)) if p99 else 0.0,
        "share_above_2m": float(np.median(high)) if high else 0.0,
        "share_below_0_3m": float(np.median(low)) if low else 0.0,
        "vehicle_points_15_25m": float(np.median(veh)) if veh else None,
        "vehicles_15_25m": len(veh),
        "pedestrian_points_15_25m": float(np.median(ped)) if ped else None,
        "pedestrians_15_25m": len(ped),
    }


def foreground_share(detector, frames: list[Frame]) -> float:
    """Median share of in-range points whose score of some class passes that class's grouping threshold."""
    import torch

    from fsd.detector import make_batch

    model = detector.model
    thr = torch.tensor(model.cfg.grouping.score_thresh)
    shares = []
    with torch.inference_mode():
        for f in frames:
            batch = make_batch([f.points], model.cfg.in_channels, "cpu")
            stages = model.forward_stages(batch)
            if stages.points is None:  # the plain variant segments nothing
                return float("nan")
            scores = stages.points.class_scores.float()  # [N, K]
            shares.append(float((scores > thr).any(dim=1).float().mean()))
    return float(np.median(shares))


def main(argv: list[str] | None = None) -> int:
    from fsd.data.real_data import resolve_real_data
    from fsd.sim import SimConfig, SimDataset

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sim-frames", type=int, default=20)
    p.add_argument(
        "--presets",
        default="training,native",
        help="comma list: training, native, benchmark, each with optional +EXTRA parts (EXTRAS: detail, "
        "structure_detail 1; trees, street_trees 1; city, taller buildings closer to the sidewalk; inverted, "
        "twin_lidar inverted; peds, pedestrian_variety 1; vehicles, vehicle_variety 1), e.g. native+detail+trees",
    )
    p.add_argument(
        "--sensor", default=None, help="force this sensor style in the simulated presets (e.g. vlp32x2)"
    )
    p.add_argument("--sets", default=",".join(SETS), help="real sets (empty: none)")
    p.add_argument("--real-data", default=None, help="the real-data folder (default: $FSD_REAL_DATA)")
    p.add_argument("--checkpoint", default=None, help="also measure the foreground share with this model")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    presets = {
        "training": SimConfig.training(),
        "native": SimConfig.native(),
        "benchmark": SimConfig.benchmark(),
    }
    sources: list[tuple[str, list[Frame]]] = []
    for name in args.presets.split(","):
        base, *extras = name.split("+")
        if base not in presets or not set(extras) <= set(EXTRAS):
            raise SystemExit(
                f"--presets: unknown preset {name!r} (training, native, benchmark, each +{'/+'.join(EXTRAS)})"
            )
        cfg = presets[base]
        for extra in extras:
            cfg = replace(cfg, **EXTRAS[extra])
        cfg = cfg if args.sensor is None else cfg.with_sensor(args.sensor)
        ds = SimDataset("val", args.sim_frames, cfg)
        label = f"sim {name}" + (f" ({args.sensor})" if args.sensor else "")
        sources.append((label, [ds[i] for i in range(len(ds))]))
    names = [n for n in args.sets.split(",") if n]
    if names:
        sources += load_sets(names, resolve_real_data(args.real_data, "--real-data"))
    detector = None
    if args.checkpoint:
        from fsd.detector import load_detector

        detector = load_detector(args.checkpoint)
    cols = ["set", "frames", "points/frame", "range p99 (m)", "points > 2 m", "points < 0.3 m", "vehicle pts 15-25 m (n)",
            "pedestrian pts 15-25 m (n)"] + (["foreground share"] if detector else [])  # fmt: skip
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    report = {}
    for name, frames in sources:
        s = frame_stats(frames)
        if detector is not None:
            s["foreground_share"] = foreground_share(detector, frames)
        report[name] = s

        def num(v, n):
            return "-" if v is None else f"{v:.0f} ({n})"

        cells = [name, str(s["frames"]), f"{s['points_per_frame']:.0f}", f"{s['range_p99_m']:.0f}",
                 f"{100 * s['share_above_2m']:.0f}%", f"{100 * s['share_below_0_3m']:.0f}%", num(s["vehicle_points_15_25m"], s["vehicles_15_25m"]),
                 num(s["pedestrian_points_15_25m"], s["pedestrians_15_25m"])]  # fmt: skip
        if detector is not None:
            cells.append(f"{100 * s['foreground_share']:.0f}%")
        print("| " + " | ".join(cells) + " |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
