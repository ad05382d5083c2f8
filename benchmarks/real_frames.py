"""How well the detector does on the real fixture frames in ../shared/data/real.

A car is "clearly visible" when its box holds >= 50 points and its centre is within 50 m. It counts as found
when a car detection with score >= --score lies within 1 m (BEV centre distance) of it (the 2 m count of
earlier reports is kept beside it). A false positive is a detection with score >= --score more than 2 m from
every labelled object (any class); KITTI labels only the front camera's field of view, so there only
detections within 40 degrees of +x count as false positives; "on sensor" counts detections of any score whose BEV centre lies within
2.5 m of the sensor's origin. Heading: full-angle error of the best car detection within 1 m of each visible
car. Prints a Markdown table.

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
    from fsd.evaluate import heading_errors

    detector = load_detector(args.checkpoint)
    car = detector.class_names.index("car")
    rows = []
    for name, frame in real_frames():
        det = detector.predict([frame.points])[0]
        counts = frame.num_points if frame.num_points is not None else np.full(len(frame.boxes), 999)
        dist = np.linalg.norm(frame.boxes[:, :2], axis=1)
        visible = (frame.labels == car) & (counts >= 50) & (dist <= 50)
        sel = (det.labels == car) & (det.scores >= args.score)
        cars, car_scores = det.boxes[sel], det.scores[sel]
        found, found_2m = 0, 0
        for box in frame.boxes[visible]:
            if len(cars):
                d = np.linalg.norm(cars[:, :2] - box[:2], axis=1)
                found += int(d.min() <= 1.0)
                found_2m += int(d.min() <= 2.0)
        errors = heading_errors(
            [(cars.astype(np.float64), car_scores, frame.boxes[visible].astype(np.float64))]
        )
        confident = det.boxes[det.scores >= args.score]
        if name.startswith("kitti/"):  # labels cover the front camera's field of view only
            confident = confident[np.abs(np.arctan2(confident[:, 1], confident[:, 0])) < np.radians(40)]
        if len(frame.boxes) and len(confident):
            near = np.linalg.norm(confident[:, None, :2] - frame.boxes[None, :, :2], axis=2).min(axis=1)
            false_pos = int((near > 2.0).sum())
        else:
            false_pos = len(confident)
        rows.append(
            {
                "frame": name,
                "points": len(frame.points),
                "visible_cars": int(visible.sum()),
                "found": found,
                "found_2m": found_2m,
                "car_detections": int(len(cars)),
                "all_detections": int(len(confident)),
                "false_positives": false_pos,
                "on_sensor": int((np.linalg.norm(det.boxes[:, :2], axis=1) < 2.5).sum()),
                "heading_errors_deg": [round(float(np.degrees(e)), 1) for e in errors],
            }
        )
    print(
        f"| frame | points | visible cars | found (1 m) | found (2 m) | car dets | false pos. "
        f"(score >= {args.score}) | on sensor | heading err < 30 deg |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ok = sum(e < 30 for e in r["heading_errors_deg"])
        print(
            f"| {r['frame']} | {r['points']} | {r['visible_cars']} | {r['found']} | {r['found_2m']} | "
            f"{r['car_detections']} | {r['false_positives']} | {r['on_sensor']} | {ok}/{len(r['heading_errors_deg'])} |"
        )
    total = sum(r["visible_cars"] for r in rows)
    found = sum(r["found"] for r in rows)
    headings = [e for r in rows for e in r["heading_errors_deg"]]
    summary = {
        "car_recall_1m": found / max(1, total),
        "false_positives_per_frame": sum(r["false_positives"] for r in rows) / max(1, len(rows)),
        "on_sensor_total": sum(r["on_sensor"] for r in rows),
        "heading_within_30deg": (sum(e < 30 for e in headings) / len(headings)) if headings else None,
    }
    print(
        f"\nfound {found} of {total} clearly visible cars within 1 m ({100 * summary['car_recall_1m']:.0f}%), "
        f"{sum(r['found_2m'] for r in rows)} within 2 m; {summary['false_positives_per_frame']:.1f} false "
        f"positives per frame; {summary['on_sensor_total']} boxes on the sensor; heading within 30 deg for "
        f"{sum(e < 30 for e in headings)} of {len(headings)} matched cars"
    )
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {"checkpoint": args.checkpoint, "score": args.score, "summary": summary, "rows": rows},
                indent=2,
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
