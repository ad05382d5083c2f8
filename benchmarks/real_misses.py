"""What a checkpoint misses on a real split: every counted labelled object without a confident box, and why.

Counted objects are those of fsd.evaluate.evaluate_real (class group, within 60 m, inside the labelled region,
enough points). An object is found when a box of its group with score >= --score lies within 1 m (BEV centre);
otherwise it is a miss of one kind:
- "low score": a box of the group within 1 m, below the score (AP still sees it, at low precision);
- "centre off": the nearest box of the group is 1-3 m away (the object is seen, its box is misplaced);
- "not found": no box of the group within 3 m.
Prints the counts per group and kind, the misses by label length (the detector's class of the label), and with
--list every miss: frame, class, range, points, label size and yaw, and the nearest box's size, yaw and score.

    .venv/bin/python benchmarks/real_misses.py --checkpoint fsd/weights/cpu.pt [--data av1-val:DIR] [--list]
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from fsd.data.real_data import default_av1_val
from fsd.data.sources import eval_frames
from fsd.detector import load_detector
from fsd.evaluate import REAL_GROUPS, REAL_MATCH_M, REAL_RANGE_M, labelled_region
from fsd.structures import Detections, Frame

CENTRE_OFF_M = 3.0
LENGTH_BINS = ((0.0, 1.5), (1.5, 5.3), (5.3, 8.0), (8.0, float("inf")))


def misses(preds: list[Detections], frames: list[Frame], class_names, score: float) -> list[dict]:
    """One record per counted object: its group, kind ("found", "low score", "centre off", "not found") and
    the nearest box of its group."""
    names = tuple(class_names)
    out = []
    for group, (members, min_points) in REAL_GROUPS.items():
        ids = [names.index(m) for m in members if m in names]
        for det, frame in zip(preds, frames, strict=True):
            g = np.asarray(frame.boxes, np.float64).reshape(-1, 7)
            lab = np.asarray(frame.labels, np.int64)
            pts = np.asarray(frame.num_points) if frame.num_points is not None else np.full(len(g), 1 << 30)
            rng_ = np.linalg.norm(g[:, :2], axis=1)
            counted = (
                np.isin(lab, ids) & (pts >= min_points) & labelled_region(frame, g) & (rng_ <= REAL_RANGE_M)
            )
            sel = np.isin(det.labels, ids)
            db, ds, dl = np.asarray(det.boxes, np.float64)[sel], np.asarray(det.scores)[sel], det.labels[sel]
            for i in np.nonzero(counted)[0]:
                d = np.linalg.norm(db[:, :2] - g[i, :2], axis=1) if len(db) else np.zeros(0)
                near = d <= REAL_MATCH_M
                if near.any() and ds[near].max() >= score:
                    kind = "found"
                elif near.any():
                    kind = "low score"
                elif len(d) and d.min() <= CENTRE_OFF_M:
                    kind = "centre off"
                else:
                    kind = "not found"
                j = int(np.argmin(d)) if len(d) else -1
                out.append({
                    "frame": frame.name, "group": group, "class": names[lab[i]], "kind": kind,
                    "range": float(rng_[i]), "points": int(pts[i]), "lwh": [round(float(v), 2) for v in g[i, 3:6]],
                    "yaw": round(float(g[i, 6]), 2),
                    "nearest": None if j < 0 else {
                        "distance": round(float(d[j]), 2), "class": names[dl[j]], "score": round(float(ds[j]), 3),
                        "lwh": [round(float(v), 2) for v in db[j, 3:6]], "yaw": round(float(db[j, 6]), 2)},
                })  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", default=None, help="a real split (default: av1-val:$FSD_REAL_DATA/argoverse1)")
    ap.add_argument("--score", type=float, default=None, help="default: the checkpoint's reporting threshold")
    ap.add_argument("--list", action="store_true", help="print every miss")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    data = args.data or default_av1_val()
    frames = eval_frames(data)
    detector = load_detector(args.checkpoint)
    score = args.score if args.score is not None else detector.model.cfg.test.report_thresh
    preds = [detector.predict([f.points])[0] for f in frames]
    rows = misses(preds, frames, detector.class_names, score)
    kinds = ("found", "low score", "centre off", "not found")
    print(f"{args.checkpoint} on {data}: {len(frames)} frames, boxes at score >= {score:g}\n")
    print("| group | counted | " + " | ".join(kinds) + " |")
    print("|---|---|" + "---|" * len(kinds))
    for group in REAL_GROUPS:
        c = Counter(r["kind"] for r in rows if r["group"] == group)
        if sum(c.values()):
            print(f"| {group} | {sum(c.values())} | " + " | ".join(str(c[k]) for k in kinds) + " |")
    print("\nMisses by label length (m), all groups:\n")
    print("| length | counted | " + " | ".join(kinds[1:]) + " |")
    print("|---|---|" + "---|" * (len(kinds) - 1))
    for lo, hi in LENGTH_BINS:
        inbin = [r for r in rows if lo <= r["lwh"][0] < hi]
        c = Counter(r["kind"] for r in inbin)
        print(f"| [{lo:g}, {hi:g}) | {len(inbin)} | " + " | ".join(str(c[k]) for k in kinds[1:]) + " |")
    if args.list:
        print()
        for r in sorted((r for r in rows if r["kind"] != "found"), key=lambda r: (r["kind"], r["frame"])):
            n = r["nearest"]
            near = "-" if n is None else (f"{n['class']} at {n['distance']:.2f} m, score {n['score']:.2f}, "
                                          f"lwh {n['lwh']}, yaw {n['yaw']:+.2f}")  # fmt: skip
            print(f"{r['kind']:10} {r['frame'][-18:]} {r['class']:10} {r['range']:5.1f} m {r['points']:5d} pts "
                  f"lwh {r['lwh']} yaw {r['yaw']:+.2f} | nearest {near}")  # fmt: skip
    if args.json:
        Path(args.json).write_text(json.dumps({"checkpoint": args.checkpoint, "data": data, "score": score,
                                               "objects": rows}, indent=1))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
