"""torch.compile per detector stage on the CPU: model time against eager, compile cost, and whether the boxes
stay the same (issue 25 point 2).

Each named stage module of the model (`correction`, `sir`, `encoder`, ...) is wrapped in
``torch.compile(module, dynamic=True)`` (inductor, dynamic shapes: token and point counts change every sweep)
on its own; the cloud (the real AV2 sweep of `fsd bench latency`, else a simulated frame) is then run in
alternating rounds, eager and compiled, so a busy machine loads both alike. Reports per stage: median ms of
each, the ratio, the seconds the first two compiled calls took (compilation), and whether the compiled model
gives the eager boxes (same count, centres within 1 cm).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/compile_stages.py --threads 1 --stages correction,sir,encoder
    ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 ... (the same on the AVX2 kernels)
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch


def main(argv: list[str] | None = None) -> int:
    import fsd
    from fsd.bench.latency import default_cloud
    from fsd.ops.hardware import machine_info

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default="cpu")
    p.add_argument(
        "--stages", default="correction,sir,encoder", help="comma list of the model's stage modules"
    )
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=4, help="alternating eager / compiled rounds")
    p.add_argument("--runs", type=int, default=3, help="forwards per round")
    p.add_argument("--max-points", type=int, default=None, help="subsample the cloud (quick checks)")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    points, name = default_cloud()
    if args.max_points and len(points) > args.max_points:
        points = points[np.random.default_rng(0).choice(len(points), args.max_points, replace=False)]
    detector = fsd.load_detector(args.checkpoint)
    model = detector.model

    def timed() -> float:
        t = time.perf_counter()
        detector.predict([points])
        return (time.perf_counter() - t) * 1e3

    ref = detector.predict([points])[0]  # also the eager warm-up
    rows = []
    print(f"input {name}: {len(points)} points; {args.threads} thread(s)")
    print("| stage | eager ms | compiled ms | ratio | compile s | same boxes |")
    print("|---|---|---|---|---|---|")
    for stage in args.stages.split(","):
        eager_mod = getattr(model, stage)
        compiled_mod = torch.compile(eager_mod, dynamic=True)
        setattr(model, stage, compiled_mod)
        t0 = time.perf_counter()
        try:
            detector.predict([points])
            detector.predict([points])
        except Exception as exc:  # a stage inductor cannot compile is a result, not a crash
            setattr(model, stage, eager_mod)
            rows.append({"stage": stage, "error": f"{type(exc).__name__}: {str(exc)[:200]}"})
            print(f"| {stage} | - | failed: {type(exc).__name__} | - | - | - |", flush=True)
            continue
        compile_s = time.perf_counter() - t0
        out = detector.predict([points])[0]
        same = len(out.boxes) == len(ref.boxes) and bool(
            np.allclose(np.asarray(out.boxes)[:, :3], np.asarray(ref.boxes)[:, :3], atol=0.01)
        )
        eager, compiled = [], []
        for _ in range(args.rounds):
            setattr(model, stage, eager_mod)
            eager += [timed() for _ in range(args.runs)]
            setattr(model, stage, compiled_mod)
            compiled += [timed() for _ in range(args.runs)]
        setattr(model, stage, eager_mod)
        e, c = float(np.median(eager)), float(np.median(compiled))
        rows.append({"stage": stage, "eager_ms": e, "compiled_ms": c, "ratio": e / c, "compile_s": compile_s,
                     "same_boxes": same})  # fmt: skip
        print(f"| {stage} | {e:.1f} | {c:.1f} | {e / c:.2f}x | {compile_s:.0f} | {same} |", flush=True)
    if args.json:
        report = {"input": name, "points": len(points), "rows": rows, "machine": machine_info()}
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
