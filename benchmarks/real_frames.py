"""How many clearly visible real cars the detector finds on the fixture frames in ../shared/data/real.

A car is "clearly visible" when its box holds >= 50 points and its centre is within 50 m. It counts as found
when a car detection with score >= --score lies within 2 m (BEV centre distance) of it. Prints a Markdown table.

    .venv/bin/python benchmarks/real_frames.py --checkpoint cpu [--json out.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

REAL = Path(__file__).resolve().parents[1] / "../shared/data/real"


def real_frames():
    from fsd.data.av2 import av2_sweep_timestamps, read_av2_sweep
    from fsd.data.kitti import read_kitti
    from fsd.data.nuscenes import read_nuscenes

    kitti = REAL / "kitti"
    info = kitti / "kitti_infos_train.pkl"
    for fid in ("000000", "000001", "000002", "000003"):
        yield f"kitti/{fid}", read_kitti(kitti / "training", fid, info_pkl=info)
    nus = REAL / "nuscenes"
    for pcd in sorted(nus.glob("*.pcd.bin")):
        yield "nuscenes/" + pcd.name[:24], read_nuscenes(pcd, next(nus.glob("*.pkl")))
    for log in sorted((REAL / "av2/sensor/val").iterdir()):
        for ts in av2_sweep_timestamps(log):
            yield f"av2/{ts}", read_av2_sweep(log, ts)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default="cpu")
    p.add_argument("--score", type=float, default=0.3)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    if not REAL.exists():
        raise SystemExit(f"{REAL} not found")
    from fsd.detector import load_detector

    detector = load_detector(args.checkpoint)
    car = detector.class_names.index("car")
    rows = []
    for name, frame in real_frames():
        det = detector.predict([frame.points])[0]
        counts = frame.num_points if frame.num_points is not None else np.full(len(frame.boxes), 999)
        dist = np.linalg.norm(frame.boxes[:, :2], axis=1)
        visible = (frame.labels == car) & (counts >= 50) & (dist <= 50)
        cars = det.boxes[(det.labels == car) & (det.scores >= args.score)]
        found = 0
        for box in frame.boxes[visible]:
            if len(cars) and np.min(np.linalg.norm(cars[:, :2] - box[:2], axis=1)) <= 2.0:
                found += 1
        rows.append(
            {
                "frame": name,
                "points": len(frame.points),
                "visible_cars": int(visible.sum()),
                "found": found,
                "car_detections": int(len(cars)),
                "all_detections": int((det.scores >= args.score).sum()),
            }
        )
    print(f"| frame | points | clearly visible cars | found | car detections (score >= {args.score}) |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['frame']} | {r['points']} | {r['visible_cars']} | {r['found']} | {r['car_detections']} |"
        )
    total = sum(r["visible_cars"] for r in rows)
    print(f"\nfound {sum(r['found'] for r in rows)} of {total} clearly visible cars")
    if args.json:
        Path(args.json).write_text(
            json.dumps({"checkpoint": args.checkpoint, "score": args.score, "rows": rows}, indent=2)
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
