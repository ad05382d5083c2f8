"""How noisy is one 4 cm row? The kept-after-shift share of checkpoints on a real split, shifted 4 cm in
eight directions.

The stability block of `fsd eval` and benchmarks/tune_real.py shifts every cloud by 4 cm along +x only. A
detector's output changes with the exact placement of the points in its voxels and windows, so another
direction of the same length gives another share; the spread over directions is the sampling noise of that one
row, and their mean a steadier estimate of it. Prints one row per checkpoint: the share kept (boxes at the
checkpoint's reporting score, or --score) after each direction's shift, their mean, standard deviation and
range.

    .venv/bin/python benchmarks/shift_noise.py --checkpoint fsd/weights/cpu.pt[,OTHER.pt] \\
        [--data av1-val:DIR] [--distance 0.04] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch

from fsd.data.real_data import default_av1_val
from fsd.data.sources import eval_frames
from fsd.detector import load_detector
from fsd.evaluate import stability


def directions(distance: float, count: int = 8) -> dict[str, tuple[float, float, float]]:
    """count horizontal shifts of the given length, evenly spread from +x (named by their angle)."""
    out = {}
    for k in range(count):
        a = 2 * math.pi * k / count
        out[f"{round(math.degrees(a))}deg"] = (distance * math.cos(a), distance * math.sin(a), 0.0)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True, help="comma list of checkpoints")
    ap.add_argument("--data", default=None, help="a real split (default: av1-val:$FSD_REAL_DATA/argoverse1)")
    ap.add_argument("--distance", type=float, default=0.04, help="shift length, m")
    ap.add_argument("--directions", type=int, default=8)
    ap.add_argument("--score", type=float, default=None, help="score of the boxes compared (default: the "
                    "checkpoint's reporting threshold)")  # fmt: skip
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.directions < 1 or args.distance <= 0:
        raise SystemExit("--directions must be >= 1 and --distance > 0")
    if args.threads:
        torch.set_num_threads(args.threads)
    data = args.data or default_av1_val()
    frames = eval_frames(data)
    motions = directions(args.distance, args.directions)
    print(f"{data}: {len(frames)} frames, {args.distance * 100:g} cm shifts\n")
    head = ["checkpoint", "score"] + list(motions) + ["mean", "std", "range"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    rows = []
    for path in args.checkpoint.split(","):
        detector = load_detector(path)
        score = args.score if args.score is not None else detector.model.cfg.test.report_thresh
        base = [detector.predict([f.points])[0] for f in frames]
        stab = stability(detector.predict, frames, base, score, motions)
        each = [stab[m]["share"] for m in motions]  # None: no box at that score in the unmoved frames
        shares = np.array([100 * v for v in each if v is not None])
        if not len(shares):
            raise SystemExit(f"{path}: no box at score {score:g} on {data}")
        rows.append({"checkpoint": path, "score": score, "stability": stab})
        cells = [path, f"{score:g}"] + ["-" if v is None else f"{100 * v:.1f}%" for v in each]
        cells += [f"{shares.mean():.1f}%", f"{shares.std(ddof=1) if len(shares) > 1 else 0.0:.1f}",
                  f"{shares.min():.1f}-{shares.max():.1f}"]  # fmt: skip
        print("| " + " | ".join(cells) + " |", flush=True)
    if args.json:
        Path(args.json).write_text(
            json.dumps({"data": data, "distance": args.distance, "rows": rows}, indent=1)
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
