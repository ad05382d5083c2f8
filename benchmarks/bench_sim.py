"""Simulator throughput: points and milliseconds per frame for the presets and each sensor style.

Usage: .venv/bin/python benchmarks/bench_sim.py [--frames 5]
Runs single-threaded (BLAS threads pinned to 1 before numpy loads) and prints a markdown table.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import time  # noqa: E402

import numpy as np  # noqa: E402

from fsd.sim import SimConfig, simulate  # noqa: E402


def configs() -> list[tuple[str, SimConfig]]:
    base = SimConfig()
    return [
        ("training (50 m, random sensor, <=45k rays)", SimConfig.training()),
        ("default 75 m, vlp32", base.with_sensor("vlp32")),
        ("default 75 m, hdl64", base.with_sensor("hdl64")),
        ("default 75 m, os128", base.with_sensor("os128")),
        ("default 75 m, hdl32", base.with_sensor("hdl32")),
        ("benchmark (200 m, hdl64)", SimConfig.benchmark()),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=5, help="frames (seeds 0..n-1) per config")
    args = parser.parse_args()
    print(f"| config | rays | points | objects (>=5 pts) | primitives | ms/frame (median of {args.frames}) |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, cfg in configs():
        simulate(10_000, cfg)  # warm-up
        rows = []
        for seed in range(args.frames):
            t0 = time.perf_counter()
            res = simulate(seed, cfg)
            ms = 1e3 * (time.perf_counter() - t0)
            f = res.frame
            assert f.num_points is not None  # the simulator stores point counts with its labels
            rows.append(
                (
                    res.sensor.num_rays,
                    len(f.points),
                    len(f.boxes),
                    int((f.num_points >= 5).sum()),
                    res.scene.prims.num_primitives,
                    ms,
                )
            )
        a = np.array(rows, dtype=np.float64)
        print(
            f"| {name} | {a[:, 0].mean():.0f} | {a[:, 1].mean():.0f} | {a[:, 2].mean():.1f} ({a[:, 3].mean():.1f}) "
            f"| {a[:, 4].mean():.0f} | {np.median(a[:, 5]):.0f} |"
        )


if __name__ == "__main__":
    main()
