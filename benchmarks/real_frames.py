"""The real-scan benchmark: every labelled real set of the real-data folder, for one or more checkpoints.

Sets (those present in the real-data folder: --real-data DIR, else $FSD_REAL_DATA; docs/ARCHITECTURE.md, "Real
data"): the KITTI fixtures (4 HDL-64 scans, labels in the front camera's view), the nuScenes sweep (HDL-32), the
AV2 sweeps (2 x VLP-32C) and the Argoverse 1 validation sweeps (the log's last third in time, av1-val). Each set
is scored with fsd.evaluate.evaluate_real: centre-distance AP at 1 m within 60 m per class group (vehicle /
pedestrian / cyclist, objects with at least 20 / 10 / 10 points), false positives per frame at the reporting
score (a detection more than 2 m from every label of any class, inside the labelled region), and the stability
block (boxes kept within 0.2 m after a 1 cm lift, a 4 cm and a 4.8 m shift along x). Prints one Markdown row per
set and checkpoint.

    .venv/bin/python benchmarks/real_frames.py --checkpoint fsd/weights/cpu.pt,benchmarks/weights/dense_cpu.pt \
        [--score 0.3] [--sets kitti,nuscenes,av2,av1-val] [--real-data DIR] [--json docs/metrics/real_frames.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

#: set name -> fsd.data.readers.load_split spec (relative to the real-data folder).
SETS = {
    "kitti": "kitti:{real}/kitti",
    "nuscenes": "nuscenes:{real}/nuscenes/n015-2018-07-24-11-22-45+0800.pkl",
    "av2": "av2:{real}/av2/sensor/val",
    "av1-val": "av1-val:{real}/argoverse1",
}


def load_sets(names: list[str], real: Path):
    """(name, frames) of each set present in the real-data folder `real`."""
    from fsd.data.readers import load_split

    out = []
    for name in filter(None, names):
        if name not in SETS:
            raise SystemExit(f"unknown real set {name!r}: expected one of {', '.join(SETS)}")
        spec = SETS[name].format(real=real)
        try:
            out.append((name, load_split(spec)))
        except FileNotFoundError:
            print(f"skipping {name}: {spec} not found", file=sys.stderr)
    return out


def score_set(detector, frames, score: float | None, stability: bool = True) -> dict:
    from fsd.evaluate import evaluate_real
    from fsd.evaluate import stability as stability_block
    from fsd.tasks import report_thresh

    thresh = report_thresh(detector) if score is None else score
    preds = [detector.predict([f.points])[0] for f in frames]
    result = evaluate_real(preds, frames, detector.class_names, thresh)
    if stability:
        result["stability"] = stability_block(detector.predict, frames, preds, thresh)
    return result


def main(argv: list[str] | None = None) -> int:
    from fsd.data.real_data import resolve_real_data
    from fsd.detector import load_detector
    from fsd.ops.hardware import machine_info

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default="fsd/weights/cpu.pt", help="comma list of checkpoints")
    p.add_argument("--score", type=float, default=None, help="reporting score (default: each checkpoint's)")
    p.add_argument("--sets", default=",".join(SETS))
    p.add_argument("--real-data", default=None, help="the real-data folder (default: $FSD_REAL_DATA)")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--no-stability", action="store_true")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    real = resolve_real_data(args.real_data, "--real-data")
    if not real.is_dir():
        raise SystemExit(f"real-data folder {real} not found")
    sets = load_sets(args.sets.split(","), real)
    stab_names = ("lift_1cm", "shift_4cm", "shift_4.8m")
    print(
        "| set | frames | checkpoint | vehicle AP | pedestrian AP | cyclist AP | FP/frame (score) | kept 1 cm lift | kept 4 cm shift | kept 4.8 m shift |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    report: dict[str, Any] = {"machine": machine_info(), "sets": {}}
    for ckpt in args.checkpoint.split(","):
        detector = load_detector(ckpt)
        for name, frames in sets:
            r = score_set(detector, frames, args.score, not args.no_stability)
            report["sets"].setdefault(name, {})[ckpt] = r
            aps = [
                "-" if r["groups"][g]["ap"] is None
                else f"{r['groups'][g]['ap']:.3f} ({r['groups'][g]['found']}/{r['groups'][g]['num_gt']})"
                for g in ("vehicle", "pedestrian", "cyclist")
            ]  # fmt: skip
            stab = r.get("stability") or {}
            kept = [f"{100 * stab[k]['share']:.1f}%" if stab.get(k, {}).get("share") is not None else "-"
                    for k in stab_names]  # fmt: skip
            print(
                f"| {name} | {len(frames)} | {ckpt} | {' | '.join(aps)} | {r['fp_per_frame']:.2f} "
                f"({r['score_thresh']:g}) | {' | '.join(kept)} |",
                flush=True,
            )
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
