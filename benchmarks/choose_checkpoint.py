"""Choose a training run's checkpoint on a REAL validation split (never on test or fixture frames).

Evaluates every step_NNNNNN.pt a run kept (`fsd train --keep-checkpoints`) with `fsd eval` on --data (results
cached beside each checkpoint as step_NNNNNN_<split kind>.json, keyed by the file's sha256 and --data), prints
one row per checkpoint (centre AP per class group, false positives per frame at the checkpoint's reporting
threshold) and the chosen one: the
highest mean of the vehicle and pedestrian APs (groups without labels in the split are left out) among the
checkpoints whose false positives per frame stay within --max-fp (decide it before the run; default: no limit).
--extra adds other checkpoints to the table and the choice, e.g. the run's average of its last kept
checkpoints (benchmarks/average_checkpoints.py).

    .venv/bin/python benchmarks/choose_checkpoint.py --run runs/cpu_v13_real_win \
        [--data av1-val:DIR] [--print-path]

--data defaults to the Argoverse 1 log's last third in the real-data folder, av1-val:$FSD_REAL_DATA/argoverse1.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

GROUPS = ("vehicle", "pedestrian")


def objective(real: dict) -> float:
    aps = [real["groups"][g]["ap"] for g in GROUPS if real["groups"][g]["ap"] is not None]
    return sum(aps) / len(aps) if aps else 0.0


def kept_checkpoints(run: str | Path, max_step: int | None = None, every: int | None = None) -> list[Path]:
    """A run's kept step_NNNNNN.pt in step order: those up to max_step (where a run was stopped) and, with
    every, only those at multiples of that many steps."""
    out = []
    for ckpt in sorted(Path(run).glob("step_*.pt")):
        step = int(ckpt.stem.removeprefix("step_"))
        if (max_step is None or step <= max_step) and (every is None or step % every == 0):
            out.append(ckpt)
    return out


def cache_path(run: Path, ckpt: Path, kind: str, digest: str) -> Path:
    """Where a checkpoint's result is cached: beside a run's own checkpoint, in the run folder for an --extra
    one (never beside a file of the repository). A cached result is used only for the same file content
    (sha256) and --data."""
    if ckpt.parent.resolve() == run.resolve():
        return ckpt.with_name(f"{ckpt.stem}_{kind}.json")
    return run / f"extra_{ckpt.stem}_{digest[:12]}_{kind}.json"


def main(argv: list[str] | None = None) -> int:
    from fsd.data.real_data import default_av1_val
    from fsd.tasks import run_eval

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, help="training run folder with step_*.pt")
    p.add_argument(
        "--data",
        default=None,
        help="a real split, e.g. av1-val:DIR (default: av1-val:$FSD_REAL_DATA/argoverse1)",
    )
    p.add_argument("--print-path", action="store_true", help="print only the chosen checkpoint's path")
    p.add_argument(
        "--extra", default="", help="comma list of further checkpoints to evaluate and choose from"
    )
    p.add_argument(
        "--max-fp",
        type=float,
        default=None,
        help="only checkpoints with at most this many false positives per frame (at their reporting score) qualify",
    )
    p.add_argument(
        "--max-step",
        type=int,
        default=None,
        help="ignore checkpoints after this step (where a run was stopped)",
    )
    p.add_argument(
        "--every", type=int, default=None, help="only the run's checkpoints at multiples of this many steps"
    )
    args = p.parse_args(argv)
    if args.data is None:
        args.data = default_av1_val()
    if args.data.startswith("sim"):
        raise SystemExit("choose on a real validation split, not on simulated frames")
    kind = args.data.partition(":")[0]
    ckpts = kept_checkpoints(args.run, args.max_step, args.every) + [
        Path(c) for c in args.extra.split(",") if c
    ]
    if not ckpts:
        raise SystemExit(f"{args.run}: no step_*.pt (train with --keep-checkpoints)")
    rows = []
    for ckpt in ckpts:
        digest = hashlib.sha256(ckpt.read_bytes()).hexdigest()
        cache = cache_path(Path(args.run), ckpt, kind, digest)
        cached = json.loads(cache.read_text()) if cache.exists() else {}
        if cached.get("sha256") == digest and cached.get("data") == args.data:
            result = cached
        else:
            result, _ = run_eval(str(ckpt), args.data, None, stability=False)
            result = {**result, "sha256": digest, "data": args.data}
            cache.write_text(json.dumps(result, indent=2) + "\n")
        rows.append((ckpt, result["real"]))
    eligible = [r for r in rows if args.max_fp is None or r[1]["fp_per_frame"] <= args.max_fp]
    if not eligible:
        raise SystemExit(f"no checkpoint of {args.run} has at most {args.max_fp} false positives per frame")
    best = max(eligible, key=lambda r: objective(r[1]))
    if args.print_path:
        print(best[0])
        return 0
    print(f"{args.data}: {len(rows)} checkpoints of {args.run}\n")
    print("| checkpoint | vehicle AP | pedestrian AP | cyclist AP | FP/frame (score) | objective |")
    print("|---|---|---|---|---|---|")
    for ckpt, real in rows:
        cells = ["-" if real["groups"][g]["ap"] is None else f"{100 * real['groups'][g]['ap']:.1f}"
                 for g in ("vehicle", "pedestrian", "cyclist")]  # fmt: skip
        mark = " **chosen**" if ckpt == best[0] else ""
        print(f"| {ckpt.name}{mark} | {' | '.join(cells)} | {real['fp_per_frame']:.2f} ({real['score_thresh']:g}) | "
              f"{100 * objective(real):.1f} |")  # fmt: skip
    print(f"\nchosen: {best[0]}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
