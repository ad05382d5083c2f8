"""How steady the detector's boxes are under small changes of the input (issue 17).

For each real scan of the real-data folder (--real-data DIR, else $FSD_REAL_DATA: its KITTI, nuScenes and AV2
scans; the reader's configured canonical frame): the share of boxes (score >= --score) with a box within 0.2 m (3D
centre) after (a) lifting the cloud by --lift metres and (b) replacing the reader's mounting by the estimate from
the scan itself (the readers' ground_z_offset="auto", fsd.data.calibrate), both compared in the sensor frame, and
the box counts of (b). Rows for each --flat-block value (encoder.flat_block at inference; default: the
checkpoint's). With --rigid, also (c) the configured cloud moved by --shift metres along x and (d) turned by --yaw
degrees about z, boxes moved back: rigid motions far smaller than the voxel, which a detector should follow box for
box; they show how much of (b) is the detector, not the estimate.
    .venv/bin/python benchmarks/stability.py --flat-block 0,8 [--rigid]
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

from fsd.data.readers import read_frame  # noqa: E402
from fsd.data.real_data import AV2_SWEEPS, KITTI_SCANS, resolve_real_data  # noqa: E402
from fsd.detector import load_detector  # noqa: E402
from fsd.evaluate import kept_boxes  # noqa: E402
from fsd.model.sst import SparseWindowEncoder  # noqa: E402
from fsd.structures import transform_points  # noqa: E402


def real_scans(real: Path) -> list[tuple[str, Path]]:
    """(name, path) of the real scans in the real-data folder `real`: KITTI velodyne scans, the nuScenes
    LIDAR_TOP sweeps, the AV2 sweeps."""
    out = [(f"kitti/{p.stem}", p) for p in sorted(real.glob(KITTI_SCANS))]
    nus = sorted(real.glob("nuscenes/*.pcd.bin"))
    out += [("nuscenes" if len(nus) == 1 else f"nuscenes/{p.name.split('.')[0]}", p) for p in nus]
    out += [(f"av2/{p.stem[-6:]}", p) for p in sorted(real.glob(AV2_SWEEPS))]
    return out


def rigid(shift_x: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    """A 4 x 4 rigid transform: a turn of yaw_deg about z, then a move of shift_x along x."""
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[0, 3] = shift_x
    return m


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="cpu")
    ap.add_argument(
        "--flat-block",
        default=None,
        help="comma list of encoder.flat_block values (default: the checkpoint's)",
    )
    ap.add_argument("--lift", type=float, default=0.01)
    ap.add_argument("--score", type=float, default=0.3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rigid", action="store_true", help="add the rigid-motion rows (c) and (d)")
    ap.add_argument("--shift", type=float, default=0.2)
    ap.add_argument("--yaw", type=float, default=0.5)
    ap.add_argument("--real-data", default=None, help="the real-data folder (default: $FSD_REAL_DATA)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    real = resolve_real_data(args.real_data, "--real-data")
    scans = real_scans(real)
    if not scans:
        print(f"no real scans in {real}")
        return 1
    det = load_detector(args.checkpoint)
    base = det.model.cfg
    blocks = (
        [base.encoder.flat_block] if args.flat_block is None else [int(b) for b in args.flat_block.split(",")]
    )
    motions = {
        f"shift {args.shift * 100:g} cm": rigid(shift_x=args.shift),
        f"yaw {args.yaw:g} deg": rigid(yaw_deg=args.yaw),
    }
    print(f"| flat_block | test | {' | '.join(name for name, _ in scans)} | all |")
    print("|---" * (len(scans) + 3) + "|")
    for block in blocks:
        cfg = replace(base, encoder=replace(base.encoder, flat_block=block))
        det.model.cfg = cfg
        encoder = det.model.encoder
        assert isinstance(encoder, SparseWindowEncoder)  # the FSD model's, which reads its own EncoderConfig
        encoder.cfg = cfg.encoder
        lift, mount, counts = [], [], []
        rigid_rows: dict[str, list[tuple[int, int]]] = {name: [] for name in motions} if args.rigid else {}
        for _, path in scans:
            ref = read_frame(path)
            auto = read_frame(path, ground_z_offset="auto")
            lifted = ref.points.copy()
            lifted[:, 2] += args.lift
            extra = [transform_points(ref.points, motions[name]) for name in rigid_rows]
            a, b, c, *rest = det.predict([ref.points, lifted, auto.points, *extra])
            lift.append(kept_boxes(a, b, args.score))
            a_s = a.transformed(ref.sensor_from_canonical)
            c_s = c.transformed(auto.sensor_from_canonical)
            mount.append(kept_boxes(a_s, c_s, args.score))
            counts.append((int((c.scores >= args.score).sum()), int((a.scores >= args.score).sum())))
            for name, d in zip(rigid_rows, rest, strict=True):
                rigid_rows[name].append(
                    kept_boxes(a, d.transformed(np.linalg.inv(motions[name])), args.score)
                )
        table = [(f"lift {args.lift * 100:g} cm", lift), ("estimated mount", mount), *rigid_rows.items()]
        for name, rows in table:
            cells = [f"{k}/{n}" for k, n in rows]
            k, n = sum(r[0] for r in rows), sum(r[1] for r in rows)
            print(f"| {block} | {name} | {' | '.join(cells)} | {k}/{n} = {k / max(n, 1):.0%} |")
        cells = [f"{e} vs {c}" for e, c in counts]
        print(f"| {block} | boxes: estimated vs configured | {' | '.join(cells)} | |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
