"""Batching (issue 15): one call on a batch of S clouds against S single calls, same detector, same clouds.

Clouds: the 4 real KITTI scans of the real-data folder ($FSD_REAL_DATA), lifted into the canonical frame
(z + 1.73 m), else simulated frames. Rounds alternate the two ways so load on a shared box hits both alike; medians
are reported.
    .venv/bin/python benchmarks/bench_batch.py --threads 2 --rounds 7 --json runs/bench_batch.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fsd.data.real_data import KITTI_SCANS, real_data_files  # noqa: E402
from fsd.detector import load_detector  # noqa: E402
from fsd.ops.hardware import machine_info  # noqa: E402


def clouds(count: int) -> tuple[list[np.ndarray], str]:
    paths = real_data_files(KITTI_SCANS)[:count]
    if len(paths) == count:
        out = []
        for p in paths:
            pts = np.fromfile(p, dtype=np.float32).reshape(-1, 4).copy()
            pts[:, 2] += 1.73  # Velodyne frame -> canonical (ground at z = 0)
            out.append(pts)
        return out, f"{count} KITTI scans ({int(np.mean([len(c) for c in out]))} points mean)"
    from fsd.sim import SimConfig, simulate_frame

    out = [simulate_frame(i, SimConfig()).points for i in range(count)]
    return out, f"{count} simulated frames"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="cpu")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    det = load_detector(args.checkpoint)
    batch, what = clouds(args.batch)
    det.predict(batch)  # warm-up
    for c in batch:
        det.predict([c])
    together, singles = [], []
    for _ in range(args.rounds):
        t0 = time.perf_counter()
        det.predict(batch)
        together.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        for c in batch:
            det.predict([c])
        singles.append((time.perf_counter() - t0) * 1e3)
    b, s = float(np.median(together)), float(np.median(singles))
    result = {
        "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": machine_info(),
        "checkpoint": args.checkpoint,
        "clouds": what,
        "threads": torch.get_num_threads(),
        "rounds": args.rounds,
        "batch_ms_median": round(b, 1),
        "singles_ms_median": round(s, 1),
        "batch_over_singles": round(b / s, 3),
    }
    print(f"{what}, {result['threads']} threads, {args.rounds} alternating rounds ({result['started']})")
    print("| way | median ms | per cloud ms |\n|---|---|---|")
    print(f"| one batch of {args.batch} | {b:.1f} | {b / args.batch:.1f} |")
    print(f"| {args.batch} single calls | {s:.1f} | {s / args.batch:.1f} |")
    print(f"batch / singles = {b / s:.2f} ({(1 - b / s) * 100:.0f}% less)")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
