"""Choose inference-time settings of a trained checkpoint on the simulated VALIDATION split (never on test).

    .venv/bin/python benchmarks/tune_inference.py --checkpoint runs/cpu_v2/model.pt --frames 60 \
        --write fsd/weights/cpu.pt

Tries other foreground score thresholds (a uniform scale, then per class by coordinate descent), then one at
a time the per-voxel foreground cap and a 4x larger one, longer car/large-vehicle CCL link distances and the final score (the IoU branch, as the paper, or
sqrt(stage-1 score x IoU)), then tighter latency caps (kept if within 0.5 AP). Each candidate is scored by
the mean of the quality-target APs (car / truck / bus 3D@0.5, pedestrian / cyclist 3D@0.25); one row per
candidate is printed, and --write saves the checkpoint with the best settings in its config (weights
untouched). The trained weights do not change, so this is not training on test.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

import torch

TARGETS = (("car", "0.5"), ("truck", "0.5"), ("bus", "0.5"), ("pedestrian", "0.25"), ("cyclist", "0.25"))


def objective(metrics: dict) -> float:
    return sum(metrics["classes"][c]["ap_3d"][t] for c, t in TARGETS) / len(TARGETS)


def main() -> None:
    from fsd.config import config_to_dict
    from fsd.data.sources import eval_frames
    from fsd.detector import Detector, load_model
    from fsd.evaluate import evaluate
    from fsd.tasks import predict_frames

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--write", help="save the checkpoint with the chosen settings here")
    ap.add_argument("--json", help="write every candidate's objective and settings here")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    model, preset, _ = load_model(args.checkpoint)
    model.eval()
    base = model.cfg
    frames = eval_frames("sim:val", args.frames)
    results = []

    names = base.class_names

    def run(settings: dict) -> dict:
        g = base.grouping
        scales = settings["fg_thresh_scale"]
        thr = tuple(min(0.9, t * scales[i]) for i, t in enumerate(g.score_thresh))
        links = tuple(d * settings["vehicle_link_scale"] if i < 3 else d for i, d in enumerate(g.link_dist))
        cfg = replace(
            base,
            test=replace(base.test, final_score=settings["final_score"]),
            grouping=replace(
                g,
                score_thresh=thr,
                link_dist=links,
                max_groups=settings.get("max_groups", g.max_groups),
                max_fg_per_class=settings.get("max_fg_per_class", g.max_fg_per_class),
                fg_cap=settings.get("fg_cap", g.fg_cap),
            ),
            correction=replace(
                base.correction,
                max_proposals=settings.get("max_proposals", base.correction.max_proposals),
            ),
        )
        model.cfg = cfg
        preds = predict_frames(Detector(model, preset, "cpu", args.checkpoint), frames, 4)
        metrics = evaluate(preds, frames, cfg.class_names)
        value = objective(metrics)
        per = {c: round(100 * metrics["classes"][c]["ap_3d"][t], 1) for c, t in TARGETS}
        print(f"{settings} objective {100 * value:.1f} {per}", flush=True)
        row = {"settings": dict(settings), "objective": value, "ap": per, "config": cfg}
        results.append(row)
        return row

    # 1. foreground thresholds: the best uniform scale for all classes, then coordinate descent (each class in
    #    turn tries the neighbouring scales with the rest fixed). Classes interact: every group is scored for every
    #    class, so loose pedestrian groups on a car become car false positives.
    k = len(names)
    # sigmoid scores start at 0.25-0.3 and only go up; softmax probabilities start at 0.4-0.5 and go both ways
    scales_tried = (0.6, 0.8, 1.0, 1.3, 1.6) if base.head.seg_loss == "softmax" else (1.0, 1.5, 2.0)
    uniform = [
        run(
            {"fg_thresh_scale": (scale,) * k, "vehicle_link_scale": 1.0, "final_score": base.test.final_score}
        )
        for scale in scales_tried
    ]
    best_row = max(uniform, key=lambda r: r["objective"])  # the first of equals, as a running best
    for c in range(k):
        # each class tries the neighbouring scales of its current one (both sides), the rest fixed
        current = best_row["settings"]["fg_thresh_scale"]
        at = scales_tried.index(current[c])
        for scale in scales_tried[max(0, at - 1) : at + 2]:
            current = best_row["settings"]["fg_thresh_scale"]
            if current[c] == scale:
                continue
            row = run(
                {
                    **best_row["settings"],
                    "fg_thresh_scale": tuple(scale if i == c else v for i, v in enumerate(current)),
                }
            )
            if row["objective"] > best_row["objective"]:
                best_row = row
    # 2. then, one at a time: the per-voxel foreground cap or a larger one (the score cap keeps a frame's
    #    highest-scoring points of a class, so a few near cars with thousands of points each can take it all
    #    and leave the other cars of the frame without foreground), longer vehicle links, the other final score
    options: dict[str, tuple[object, ...]] = {
        "fg_cap": tuple(m for m in ("voxel",) if m != base.grouping.fg_cap),
        "max_fg_per_class": (4 * base.grouping.max_fg_per_class,),
        "vehicle_link_scale": (1.5,),
    }
    if base.variant == "full":
        options["final_score"] = ("product" if base.test.final_score == "iou" else "iou",)
    for key, values in options.items():
        for v in values:
            row = run({**best_row["settings"], key: v})
            if row["objective"] > best_row["objective"]:
                best_row = row
    # 3. tighter latency caps (groups per frame, proposals into group correction), kept if the validation
    #    objective stays within 0.5 AP: the 100k-point 200 m sweeps of the latency benchmark hit the caps
    g = best_row["config"]
    caps = {
        "max_groups": min(150, g.grouping.max_groups),
        "max_proposals": min(100, g.correction.max_proposals),
    }
    row = run({**best_row["settings"], **caps})
    if row["objective"] >= best_row["objective"] - 0.005:
        best_row = row
    best = best_row
    print(f"best on sim:val ({args.frames} frames): {best['settings']}")
    if args.json:
        rows = [{k: v for k, v in r.items() if k != "config"} for r in results]
        open(args.json, "w").write(json.dumps({"frames": args.frames, "candidates": rows}, indent=2))
    if args.write:
        ckpt = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
        ckpt["config"] = config_to_dict(best["config"])
        ckpt["inference_tuned"] = {"split": "sim:val", "frames": args.frames, **best["settings"]}
        torch.save(ckpt, args.write)
        print(f"wrote {args.write}")


if __name__ == "__main__":
    main()
