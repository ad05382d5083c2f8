"""Choose inference-time settings of a trained checkpoint on the simulated VALIDATION split (never on test).

    .venv/bin/python benchmarks/tune_inference.py --checkpoint runs/cpu_v2/model.pt --frames 60 \
        --write fsd/weights/cpu.pt

Tries the final score (the IoU branch, as the paper, or sqrt(stage-1 score x IoU)) and the car/large-vehicle
CCL link distances, scores each candidate by the mean of the quality-target APs (car / truck / bus 3D@0.5,
pedestrian / cyclist 3D@0.25), prints one row per candidate, and with --write saves the checkpoint with the best
settings in its config (weights untouched). The trained weights do not change, so this is not training on test.
"""

from __future__ import annotations

import argparse
import itertools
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
    g = base.grouping
    candidates = []
    scores = ("iou", "product") if base.variant == "full" else (base.test.final_score,)
    for final, scale in itertools.product(scores, (1.0, 1.5)):
        links = tuple(d * scale if i < 3 else d for i, d in enumerate(g.link_dist))  # vehicles only
        cfg = replace(base, test=replace(base.test, final_score=final), grouping=replace(g, link_dist=links))
        candidates.append(({"final_score": final, "vehicle_link_scale": scale}, cfg))
    results = []
    for settings, cfg in candidates:
        model.cfg = cfg
        preds = predict_frames(Detector(model, preset, "cpu", args.checkpoint), frames, 4)
        metrics = evaluate(preds, frames, cfg.class_names)
        value = objective(metrics)
        per = {c: round(100 * metrics["classes"][c]["ap_3d"][t], 1) for c, t in TARGETS}
        print(f"{settings} objective {100 * value:.1f} {per}", flush=True)
        results.append({"settings": settings, "objective": value, "ap": per, "config": cfg})
    best = max(results, key=lambda r: r["objective"])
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
