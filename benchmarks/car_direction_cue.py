"""Is a simulated car's front distinguishable from its back? (docs/TRAINING.md, recipe item 5)

    .venv/bin/python benchmarks/car_direction_cue.py --frames 8

For every car with >= 50 points in simulated training frames, the gap between the end of the box that faces the
sensor and the nearest of its tallest points (top quarter of its height), as a fraction of the length: a car
seen from the front shows its hood before the cabin, one seen from the back a short trunk. Prints both groups.
"""

from __future__ import annotations

import argparse

import numpy as np


def main(argv: list[str] | None = None) -> None:
    from fsd.sim import SimConfig, SimDataset

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8)
    args = ap.parse_args(argv)
    ds = SimDataset("train", args.frames, SimConfig.training())
    gaps: dict[bool, list[float]] = {True: [], False: []}
    for i in range(args.frames):
        f = ds[i]
        for b, label in zip(f.boxes, f.labels, strict=True):
            if label != 0:
                continue
            c, s = np.cos(-b[6]), np.sin(-b[6])
            d = f.points[:, :3] - b[:3]
            lx, ly, lz = c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1], d[:, 2]
            inside = (abs(lx) < b[3] / 2) & (abs(ly) < b[4] / 2) & (abs(lz) < b[5] / 2)
            if inside.sum() < 50:
                continue
            x, z = lx[inside], lz[inside]
            top = z > z.min() + 0.75 * (z.max() - z.min())
            if top.sum() < 5:
                continue
            front_visible = bool(c * -b[0] - s * -b[1] > 0)  # the sensor lies ahead of the car
            gap = (b[3] / 2 - x[top].max()) if front_visible else (x[top].min() + b[3] / 2)
            gaps[front_visible].append(float(gap / b[3]))
    for front, name in ((True, "front faces the sensor"), (False, "back faces the sensor")):
        g = np.array(gaps[front])
        if len(g):
            lo, hi = np.percentile(g, [10, 90])
            print(
                f"{name}: {len(g)} cars, end-to-cabin gap / length mean {g.mean():.3f}, p10-p90 {lo:.3f}-{hi:.3f}"
            )


if __name__ == "__main__":
    main()
