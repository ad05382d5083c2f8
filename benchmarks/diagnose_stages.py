"""Where an FSD checkpoint loses objects, stage by stage, on simulated validation frames (per class):

    .venv/bin/python benchmarks/diagnose_stages.py --checkpoint fsd/weights/cpu.pt --frames 20

seg recall (ground-truth points above the class's foreground threshold), seg precision (foreground points inside
a box of that class), vote error (voted centre to box centre, BEV, metres), share of boxes with at least one
group centre inside, groups per such box (fragmentation), and the stage-1 3D IoU and label of the best-scoring
group in each box. Boxes with fewer than 5 points are ignored, as in training.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def main() -> None:
    from fsd.data.sources import eval_frames
    from fsd.detector import load_model
    from fsd.model.fsd import FSD
    from fsd.model.targets import first_containing_box
    from fsd.ops.boxes import iou_3d_aligned
    from fsd.train import frames_to_batch

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--threads", type=int, default=0)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    model, _, _ = load_model(args.checkpoint)
    if not isinstance(model, FSD):
        raise SystemExit("diagnose_stages needs an FSD checkpoint, not the dense counterpart")
    model.eval()
    cfg = model.cfg
    if cfg.variant == "plain":
        raise SystemExit("diagnose_stages needs a variant with segmentation and grouping (agg, nogc, full)")
    k = cfg.num_classes
    thr = cfg.grouping.score_thresh
    # per class: boxes, gt points, gt points above thr, vote error sum, boxes with a group, IoU sum, label ok,
    # groups in boxes, foreground points, foreground points of the right class
    st = np.zeros((k, 10))
    with torch.inference_mode():
        for frame in eval_frames("sim:val", args.frames):
            batch, targets = frames_to_batch([frame], cfg, "cpu", 0, 5)
            out = model.forward_stages(batch)  # the model's own stages, not a re-implementation
            pts, groups, stage1 = out.points, out.groups, out.stage1
            assert pts is not None and groups is not None  # not the plain variant (refused above)
            xyz, scores, offsets = pts.points[:, :3], pts.class_scores, pts.votes
            point_box = first_containing_box(xyz, pts.batch_idx, targets)
            label = torch.where(point_box >= 0, targets.labels[point_box.clamp_min(0)], -1)
            for c in range(k):
                fg = scores[:, c] > thr[c]
                st[c, 8] += int(fg.sum())
                st[c, 9] += int((fg & (label == c)).sum())
            for b in range(len(targets.boxes)):
                c = int(targets.labels[b])
                m = point_box == b
                st[c, 0] += 1
                st[c, 1] += int(m.sum())
                st[c, 2] += int((scores[m, c] > thr[c]).sum())
                st[c, 3] += float((xyz[m, :2] + offsets[m, c, :2] - targets.boxes[b, :2]).norm(dim=1).sum())
            if groups.num_groups == 0:
                continue
            s1, l1 = stage1.scores, stage1.labels
            group_box = first_containing_box(groups.group_center, groups.group_batch, targets)
            for b in range(len(targets.boxes)):
                c = int(targets.labels[b])
                inside = torch.nonzero(group_box == b).flatten()
                if len(inside) == 0:
                    continue
                best = inside[s1[inside].argmax()]
                st[c, 4] += 1
                st[c, 5] += float(iou_3d_aligned(stage1.boxes[best : best + 1], targets.boxes[b : b + 1])[0])
                st[c, 6] += int(l1[best] == c)
                st[c, 7] += len(inside)
    print(
        "| class | boxes | seg recall | seg precision | vote error m | boxes with a group | groups per box "
        "| best group IoU | best group label ok |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for c in range(k):
        s = st[c]
        print(
            f"| {cfg.class_names[c]} | {int(s[0])} | {s[2] / max(1, s[1]):.2f} | {s[9] / max(1, s[8]):.2f} | "
            f"{s[3] / max(1, s[1]):.2f} | {s[4] / max(1, s[0]):.2f} | {s[7] / max(1, s[4]):.1f} | "
            f"{s[5] / max(1, s[4]):.2f} | {s[6] / max(1, s[4]):.2f} |"
        )


if __name__ == "__main__":
    main()
