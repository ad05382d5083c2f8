"""Choose group correction's per-class flip bias (`InferenceConfig.flip_bias`) on the simulated VALIDATION split.

    .venv/bin/python benchmarks/tune_flip_bias.py --checkpoint fsd/weights/cpu.pt --frames 40 \
        --write fsd/weights/cpu.pt --json docs/metrics/fsd_flip_bias.json

The stage-2 "reversed" head turns a box by 180 degrees when its logit is above the class's bias. A bias moves only
headings, never boxes or scores (AP is unchanged), and only those of its own class, so one sweep of a common bias
gives every class's curve: the share of matched ground truth within 30 degrees (`fsd.evaluate`'s heading). A class
takes the best bias of the sweep only where it has at least --min-matched matched objects and gains at least
--min-gain points over 0 (ties: the smallest |bias|); otherwise 0. The weights do not change.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

import torch

BIASES = (-1.0, -0.5, 0.0, 0.5, 1.0)


def main() -> None:
    from fsd.config import config_to_dict
    from fsd.data.sources import eval_frames
    from fsd.detector import Detector, load_model
    from fsd.evaluate import evaluate
    from fsd.tasks import predict_frames

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--min-matched", type=int, default=100)
    ap.add_argument("--min-gain", type=float, default=2.0, help="percentage points within 30 degrees")
    ap.add_argument("--write", help="save the checkpoint with the chosen biases here")
    ap.add_argument("--json", help="write the sweep and the choice here")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    model, preset, _ = load_model(args.checkpoint)
    model.eval()
    base = model.cfg
    if not base.correction.direction:
        raise SystemExit("the checkpoint has no reversed-heading head (correction.direction is off)")
    names = base.class_names
    frames = eval_frames("sim:val", args.frames)
    sweep = {}
    for b in BIASES:
        model.cfg = replace(base, test=replace(base.test, flip_bias=(b,) * len(names)))
        metrics = evaluate(
            predict_frames(Detector(model, preset, "cpu", args.checkpoint), frames, 4), frames, names
        )
        sweep[b] = {c: metrics["classes"][c]["heading"] for c in names}
        cells = ", ".join(
            f"{c} {100 * h['within_30deg']:.1f}% of {h['matched']}" for c, h in sweep[b].items()
        )
        print(f"bias {b:+.1f}: {cells}", flush=True)
    chosen = []
    for c in names:
        at0 = sweep[0.0][c]
        best = max(BIASES, key=lambda b: (sweep[b][c]["within_30deg"], -abs(b)))
        gain = 100 * (sweep[best][c]["within_30deg"] - at0["within_30deg"])
        chosen.append(best if at0["matched"] >= args.min_matched and gain >= args.min_gain else 0.0)
    flip_bias = tuple(chosen)
    print(f"chosen on sim:val ({args.frames} frames): flip_bias {dict(zip(names, flip_bias, strict=True))}")
    if args.json:
        rows = {str(b): v for b, v in sweep.items()}
        out = {"frames": args.frames, "sweep": rows, "flip_bias": dict(zip(names, flip_bias, strict=True))}
        open(args.json, "w").write(json.dumps(out, indent=2))
    if args.write:
        ckpt = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
        ckpt["config"] = config_to_dict(replace(base, test=replace(base.test, flip_bias=flip_bias)))
        ckpt.setdefault("inference_tuned", {})["flip_bias"] = {
            "split": "sim:val",
            "frames": args.frames,
            "values": flip_bias,
        }
        torch.save(ckpt, args.write)
        print(f"wrote {args.write}")


if __name__ == "__main__":
    main()
