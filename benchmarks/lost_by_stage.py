"""Where the boxes that a small shift loses go missing: the stage-1 proposal, or refinement and scoring.

For each frame of a split (default: av1-val), the cloud moved by --shift metres along x, boxes moved back. A
confident box (score >= --score; default: the checkpoint's reporting score) is kept when the moved cloud gives a
confident box within 0.2 m (fsd.evaluate.kept_boxes). For every lost box, its proposal (the NMS'd stage-1 box it
was refined from) is compared with the moved cloud's proposals: "proposal steady" (one within 0.2 m: stage 2 or the
score lost it), "proposal moved" (0.2-1 m) or "proposal gone" (none within 1 m); the last two are split by the
foreground points of the proposal's stage-1 group (< --small, or more).
    .venv/bin/python benchmarks/lost_by_stage.py --checkpoint fsd/weights/cpu.pt [--data av1-val:DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fsd.evaluate import STABILITY_KEEP_M  # noqa: E402


def _stages(model, points: np.ndarray):
    from fsd.detector import make_batch

    with torch.inference_mode():
        return model.forward_stages(make_batch([points], model.cfg.in_channels, "cpu"))


def lost_by_stage(
    model, clouds: list[np.ndarray], shift: float, score: float, small: int = 10
) -> dict[str, int]:
    """Counts over clouds [N_i, F]: "boxes" (confident), "kept", and the lost ones by cause (module docstring)."""
    move = np.array([shift, 0.0, 0.0], np.float32)
    out = dict.fromkeys(("boxes", "kept", "proposal steady", "proposal moved", "proposal gone"), 0)
    out |= {"moved or gone, small group": 0, "moved or gone, larger group": 0}
    for cloud in clouds:
        moved_cloud = np.array(cloud, np.float32, copy=True)
        moved_cloud[:, :3] += move
        a, b = _stages(model, cloud), _stages(model, moved_cloud)
        assert a.rois is not None and a.refined is not None and a.groups is not None and b.rois is not None
        dets_b = b.detections.boxes.numpy().copy()
        dets_b[:, :3] -= move
        conf_b = dets_b[b.detections.scores.numpy() >= score]
        rois_b = b.rois.boxes.numpy().copy()
        rois_b[:, :3] -= move
        refined_a, rois_a, stage1_a = a.refined.boxes.numpy(), a.rois.boxes.numpy(), a.stage1.boxes.numpy()
        group_size = np.bincount(a.groups.point_to_group.numpy(), minlength=a.groups.num_groups)
        for box, s in zip(a.detections.boxes.numpy(), a.detections.scores.numpy(), strict=True):
            if s < score:
                continue
            out["boxes"] += 1
            if len(conf_b) and np.linalg.norm(conf_b[:, :3] - box[:3], axis=1).min() <= STABILITY_KEEP_M:
                out["kept"] += 1
                continue
            roi = rois_a[np.abs(refined_a - box).sum(axis=1).argmin()]  # the proposal it was refined from
            dist = np.linalg.norm(rois_b[:, :3] - roi[:3], axis=1).min() if len(rois_b) else np.inf
            if dist <= STABILITY_KEEP_M:
                out["proposal steady"] += 1
                continue
            out["proposal moved" if dist <= 1.0 else "proposal gone"] += 1
            group = np.abs(stage1_a - roi).sum(axis=1).argmin()  # stage-1 boxes are one per group
            out[
                "moved or gone, small group" if group_size[group] < small else "moved or gone, larger group"
            ] += 1
    return out


def main(argv: list[str] | None = None) -> int:
    from fsd.data.real_data import default_av1_val
    from fsd.data.sources import eval_frames
    from fsd.detector import load_detector
    from fsd.ops.hardware import machine_info

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="fsd/weights/cpu.pt")
    ap.add_argument("--data", default=None, help="a split (default: av1-val:$FSD_REAL_DATA/argoverse1)")
    ap.add_argument("--shift", type=float, default=0.04, help="metres along x")
    ap.add_argument("--score", type=float, default=None, help="default: the checkpoint's reporting score")
    ap.add_argument("--small", type=int, default=10, help="foreground points below which a group is small")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    model = load_detector(args.checkpoint).model
    score = args.score if args.score is not None else model.cfg.test.report_thresh
    frames = eval_frames(args.data or default_av1_val())
    counts = lost_by_stage(model, [f.points for f in frames], args.shift, score, args.small)
    print(f"{len(frames)} frames, shift {args.shift} m, score {score}: " + json.dumps(counts))
    if args.json:
        report = {
            "machine": machine_info(),
            "checkpoint": args.checkpoint,
            "frames": len(frames),
            "shift": args.shift,
        }
        Path(args.json).write_text(json.dumps({**report, "score": score, **counts}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
