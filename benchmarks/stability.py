"""How steady the detector's boxes are under small changes of the input (issue 17).

For each real KITTI scan beside the repository (reader-configured canonical frame): the share of boxes
(score >= --score) with a box within 0.2 m (3D centre) after (a) lifting the cloud by --lift metres and (b)
replacing the reader's mounting by the estimate from the scan itself (fsd.data.calibrate), both compared in
the sensor frame. Rows for each --flat-block value (encoder.flat_block at inference; 0 is the trained one).
    .venv/bin/python benchmarks/stability.py --flat-block 0,8
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fsd.data.calibrate import estimate_mount  # noqa: E402
from fsd.data.readers import read_frame  # noqa: E402
from fsd.detector import load_detector  # noqa: E402
from fsd.model.sst import SparseWindowEncoder  # noqa: E402
from fsd.structures import transform_points  # noqa: E402

KITTI_DIR = ROOT.parent / "shared" / "data" / "real" / "kitti" / "training" / "velodyne"


def kept(a, b, score: float) -> tuple[int, int]:
    """(boxes of a with a box of b within 0.2 m, boxes of a), both at score >= score."""
    boxes_a, boxes_b = a.boxes[a.scores >= score], b.boxes[b.scores >= score]
    if len(boxes_a) == 0:
        return 0, 0
    if len(boxes_b) == 0:
        return 0, len(boxes_a)
    dist = np.linalg.norm(boxes_a[:, None, :3] - boxes_b[None, :, :3], axis=2).min(axis=1)
    return int((dist <= 0.2).sum()), len(boxes_a)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="cpu")
    ap.add_argument("--flat-block", default="0", help="comma list of encoder.flat_block values")
    ap.add_argument("--lift", type=float, default=0.01)
    ap.add_argument("--score", type=float, default=0.3)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    scans = sorted(KITTI_DIR.glob("*.bin"))
    if not scans:
        print(f"no KITTI scans in {KITTI_DIR}")
        return 1
    det = load_detector(args.checkpoint)
    base = det.model.cfg
    print(f"| flat_block | test | {' | '.join(p.stem for p in scans)} | all |")
    print("|---" * (len(scans) + 3) + "|")
    for block in (int(b) for b in args.flat_block.split(",")):
        cfg = replace(base, encoder=replace(base.encoder, flat_block=block))
        det.model.cfg = cfg
        encoder = det.model.encoder
        assert isinstance(encoder, SparseWindowEncoder)  # the FSD model's, which reads its own EncoderConfig
        encoder.cfg = cfg.encoder
        lift, mount = [], []
        for path in scans:
            ref = read_frame(path)
            lifted = ref.points.copy()
            lifted[:, 2] += args.lift
            raw = np.fromfile(path, "<f4").reshape(-1, 4)
            est = estimate_mount(raw)
            a, b, c = det.predict([ref.points, lifted, transform_points(raw, est.canonical_from_sensor)])
            lift.append(kept(a, b, args.score))
            a_s = a.transformed(ref.sensor_from_canonical)
            c_s = c.transformed(np.linalg.inv(est.canonical_from_sensor))
            mount.append(kept(a_s, c_s, args.score))
        for name, rows in ((f"lift {args.lift * 100:g} cm", lift), ("estimated mount", mount)):
            cells = [f"{k}/{n}" for k, n in rows]
            k, n = sum(r[0] for r in rows), sum(r[1] for r in rows)
            print(f"| {block} | {name} | {' | '.join(cells)} | {k}/{n} = {k / max(n, 1):.0%} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
