"""Inference settings of a checkpoint judged on a REAL validation split (default: the AV1 log's last third).

    .venv/bin/python benchmarks/tune_real.py --checkpoint fsd/weights/cpu.pt \
        [--data av1-val:DIR] [--json out.json] [--write OUT.pt --pick NAME]

--data defaults to av1-val:$FSD_REAL_DATA/argoverse1 (the real-data folder: docs/ARCHITECTURE.md, "Real data").

Each candidate overrides the grouping (foreground thresholds, the per-voxel foreground cap, the frame caps)
and is scored with fsd.evaluate.evaluate_real (centre AP per class group, false positives per frame at each
--report score) and its stability block, plus the mean model time per frame. One row per candidate. With
--write, the checkpoint is saved with the --pick candidate's settings and --report-thresh as its reporting
threshold (InferenceConfig.report_thresh); the weights are untouched. Choose on validation only.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

import torch


def candidates(base) -> dict[str, dict]:
    """name -> grouping overrides (key "flat_block": the encoder's; "z_clamp": VoxelConfig's; "final_score" and
    "nms_iou": InferenceConfig's; "max_proposals": CorrectionConfig's, stage 2's proposals per frame). "local": a
    fixed points-per-voxel cap and no binding frame caps; "window": attention groups cut per window
    (encoder.flat_block 1); "product": the final score sqrt(stage-1 score x predicted IoU) instead of the IoU
    branch alone; "zclamp": points beyond the z bounds moved onto them; "min group N": groups of fewer than N
    foreground points dropped (GroupingConfig.min_group_points, per class; "min vehicle group N": car, truck and
    bus only); "vehicle thr xS": car, truck and bus foreground thresholds x S."""
    g = base.grouping
    local = {"fg_cap": "voxel", "fg_voxel_k": 8, "max_fg_per_class": 30000, "max_groups": 1000}
    official = tuple(min(t, 0.5) for t in g.score_thresh[:3]) + tuple(g.score_thresh[3:])

    def vehicle_thresholds(scale: float) -> tuple[float, ...]:
        """Car, truck and bus foreground thresholds scaled; pedestrian and cyclist unchanged."""
        return tuple(t * scale for t in g.score_thresh[:3]) + tuple(g.score_thresh[3:])

    return {
        "shipped": {},
        "local k8": local,
        "local k4": {**local, "fg_voxel_k": 4},
        "local k8 rois300": {**local, "max_proposals": 300},
        "local k8 thr<=0.5": {**local, "score_thresh": official},
        "local k8 thr x0.85": {**local, "score_thresh": tuple(t * 0.85 for t in g.score_thresh)},
        "local k8 thr x1.1": {**local, "score_thresh": tuple(min(0.95, t * 1.1) for t in g.score_thresh)},
        "window": {"flat_block": 1},
        "window local k8": {**local, "flat_block": 1},
        "product": {"final_score": "product"},
        "product local k8": {**local, "final_score": "product"},
        "product link x1.3": {"final_score": "product", "link_dist": tuple(d * 1.3 for d in g.link_dist)},
        "product link x0.8": {"final_score": "product", "link_dist": tuple(d * 0.8 for d in g.link_dist)},
        "product votes>=1": {"final_score": "product", "min_votes_per_cell": 1},
        "product nms 0.1": {"final_score": "product", "nms_iou": 0.1},
        "product nms 0.4": {"final_score": "product", "nms_iou": 0.4},
        "zclamp": {"z_clamp": True},
        "product zclamp": {"final_score": "product", "z_clamp": True},
        "min group 3": {"min_group_points": (3,) * 5},
        "min group 5": {"min_group_points": (5,) * 5},
        "min group 8": {"min_group_points": (8,) * 5},
        "vehicle thr x0.85": {"score_thresh": vehicle_thresholds(0.85)},
        "vehicle thr x0.7": {"score_thresh": vehicle_thresholds(0.7)},
        "min vehicle group 3": {"min_group_points": (3, 3, 3, 0, 0)},
        "min vehicle group 5": {"min_group_points": (5, 5, 5, 0, 0)},
        "min vehicle group 8": {"min_group_points": (8, 8, 8, 0, 0)},
    }


def with_settings(base, settings: dict):
    """base with a candidate's overrides applied."""
    settings = dict(settings)
    cfg = base
    if "flat_block" in settings:
        cfg = replace(cfg, encoder=replace(cfg.encoder, flat_block=settings.pop("flat_block")))
    if "z_clamp" in settings:
        cfg = replace(cfg, voxel=replace(cfg.voxel, z_clamp=settings.pop("z_clamp")))
    if "max_proposals" in settings:
        cfg = replace(cfg, correction=replace(cfg.correction, max_proposals=settings.pop("max_proposals")))
    test_keys = {k: settings.pop(k) for k in ("final_score", "nms_iou") if k in settings}
    if test_keys:
        cfg = replace(cfg, test=replace(cfg.test, **test_keys))
    return replace(cfg, grouping=replace(cfg.grouping, **settings))


def apply(model, cfg) -> None:
    """Set a loaded model's config, the encoder's own copy included."""
    model.cfg = cfg
    model.encoder.cfg = cfg.encoder


def main(argv: list[str] | None = None) -> int:
    from fsd.data.real_data import default_av1_val
    from fsd.data.sources import eval_frames
    from fsd.detector import load_detector
    from fsd.evaluate import evaluate_real, stability

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="fsd/weights/cpu.pt")
    ap.add_argument("--data", default=None, help="a real split (default: av1-val:$FSD_REAL_DATA/argoverse1)")
    ap.add_argument("--only", default=None, help="comma list of candidate names to run")
    ap.add_argument("--report", default="0.3,0.4,0.5", help="comma list of reporting scores to count FPs at")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--no-stability", action="store_true")
    ap.add_argument(
        "--stability-at",
        type=float,
        default=None,
        help="score of the stability block (default: the first --report)",
    )
    ap.add_argument("--json", default=None)
    ap.add_argument("--write", default=None, help="save the checkpoint with --pick's settings here")
    ap.add_argument("--pick", default=None, help="candidate written by --write")
    ap.add_argument(
        "--report-thresh", type=float, default=None, help="InferenceConfig.report_thresh written by --write"
    )
    args = ap.parse_args(argv)
    if args.data is None:
        args.data = default_av1_val()
    if args.threads:
        torch.set_num_threads(args.threads)
    detector = load_detector(args.checkpoint)
    base = detector.model.cfg
    frames = eval_frames(args.data)
    reports = [float(s) for s in args.report.split(",")]
    cands = candidates(base)
    if args.write:
        if args.pick not in cands or args.report_thresh is None:
            raise SystemExit(f"--write needs --pick (one of {list(cands)}) and --report-thresh")
        from fsd.detector import save_checkpoint

        cfg = with_settings(base, cands[args.pick])
        cfg = replace(cfg, test=replace(cfg.test, report_thresh=args.report_thresh))
        apply(detector.model, cfg)
        ckpt = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
        extra = {k: v for k, v in ckpt.items() if k not in ("model", "config", "preset", "version")}
        extra["inference_tuned"] = {
            **extra.get("inference_tuned", {}),
            "real": {"split": args.data, "candidate": args.pick, "report_thresh": args.report_thresh},
        }
        save_checkpoint(args.write, detector.model, ckpt.get("preset", "cpu"), extra)
        print(f"wrote {args.write}: {args.pick}, report_thresh {args.report_thresh}")
        return 0
    names = list(cands) if args.only is None else args.only.split(",")
    rows = []
    head = ["candidate", "vehicle AP", "ped AP", "cyc AP"] + [f"FP@{r:g}" for r in reports]
    head += ["kept lift", "kept 4cm", "kept 4.8m", "ms/frame"]
    print(f"{args.data}: {len(frames)} frames, {args.checkpoint}\n")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for name in names:
        apply(detector.model, with_settings(base, cands[name]))
        t0 = time.perf_counter()
        preds = [detector.predict([f.points])[0] for f in frames]
        ms = (time.perf_counter() - t0) * 1000 / max(1, len(frames))
        real = {r: evaluate_real(preds, frames, detector.class_names, r) for r in reports}
        first = real[reports[0]]
        at = reports[0] if args.stability_at is None else args.stability_at
        stab = {} if args.no_stability else stability(detector.predict, frames, preds, at)
        row = {
            "candidate": name,
            "settings": cands[name],
            "ms_per_frame": ms,
            "real": real,
            "stability": stab,
        }
        rows.append(row)
        cells = [name] + [
            "-" if first["groups"][g]["ap"] is None else f"{100 * first['groups'][g]['ap']:.1f}"
            for g in ("vehicle", "pedestrian", "cyclist")
        ]
        cells += [f"{real[r]['fp_per_frame']:.2f}" for r in reports]
        cells += [
            f"{100 * stab[k]['share']:.1f}%" if stab else "-" for k in ("lift_1cm", "shift_4cm", "shift_4.8m")
        ]
        cells.append(f"{ms:.0f}")
        print("| " + " | ".join(cells) + " |", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(
                {"data": args.data, "checkpoint": args.checkpoint, "rows": rows}, fh, indent=2, default=float
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
