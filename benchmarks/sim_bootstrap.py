"""How much of a simulated-AP difference between checkpoints is the test set's draw? A paired bootstrap.

Runs every checkpoint on the same simulated test frames (fp32), then resamples the frames with replacement
(the same draw for every checkpoint) and recomputes each class's headline AP (3D AP at IoU 0.5 for vehicles,
0.25 for pedestrians and cyclists: the acceptance targets' definition) and the share of car headings within
30 degrees. Prints, per class, each checkpoint's AP on the full set with its bootstrap standard deviation,
and each checkpoint's difference from the first one: the mean, the 5-95% interval, and the share of
resamples in which it is lower. A difference whose interval holds 0 is within the draw of these frames.

    .venv/bin/python benchmarks/sim_bootstrap.py --checkpoint fsd/weights/cpu.pt,OTHER.pt[,...] \\
        [--frames 200] [--samples 1000] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from fsd.data.sources import eval_frames
from fsd.detector import load_detector
from fsd.evaluate import paired_bootstrap
from fsd.ops.hardware import machine_info
from fsd.tasks import predict_frames, set_precision


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.1f}"


def format_bootstrap(res: dict, names: list[str]) -> str:
    """Markdown: one row per class (and the car heading) and checkpoint."""
    head = ["class", "checkpoint", "AP", "bootstrap std", "minus first: mean", "5-95%", "lower in"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    entries = [(f"{k} 3D@{v['iou']:g} ({v['num_gt']} GT)", v) for k, v in res["classes"].items()]
    entries.append((f"{res['heading']['class']} heading <30deg", res["heading"]))
    for label, e in entries:
        for m, name in enumerate(names):
            d = e["diff"][m] if e.get("diff") else None
            std = e["std"][m] if e.get("std") else None
            cells = [label if m == 0 else "", name, _pct(e["ap"][m]), _pct(std)]
            if m == 0 or d is None:
                cells += ["", "", ""]
            else:
                cells += [f"{100 * d['mean']:+.1f}", f"{100 * d['lo']:+.1f} to {100 * d['hi']:+.1f}",
                          f"{100 * d['below']:.0f}%"]  # fmt: skip
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True, help="comma list; differences are taken from the first")
    ap.add_argument("--data", default="sim:test")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--precision", default="fp32", help="fp32 (default), bf16 or auto")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.frames < 2 or args.samples < 2:
        raise SystemExit("--frames and --samples must be >= 2")
    if args.threads:
        torch.set_num_threads(args.threads)
    names = args.checkpoint.split(",")
    frames = eval_frames(args.data, args.frames)
    t0 = time.time()
    preds, class_names = [], None
    for path in names:
        detector = load_detector(path)
        set_precision(detector.model, args.precision)
        if class_names is not None and tuple(detector.class_names) != class_names:
            raise SystemExit(f"{path}: class names {detector.class_names} differ from the first checkpoint's")
        class_names = tuple(detector.class_names)
        preds.append(predict_frames(detector, frames))
        print(f"{path}: {len(frames)} frames predicted ({time.time() - t0:.0f} s)", flush=True)
    assert class_names is not None
    res = paired_bootstrap(preds, frames, class_names, samples=args.samples, seed=args.seed)
    print(f"\n{args.data}, {len(frames)} frames, {args.samples} paired resamples (seed {args.seed})\n")
    print(format_bootstrap(res, names))
    if args.json:
        out = {"checkpoints": names, "data": args.data, "precision": args.precision, **res,
               "machine": machine_info(args.precision), "seconds": round(time.time() - t0, 1)}  # fmt: skip
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
