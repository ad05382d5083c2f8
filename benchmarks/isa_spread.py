"""How far `fsd eval` metrics move across CPU kernel ISAs and thread counts (the tolerance of the pinned tests).

Runs the same evaluation in fresh processes under each setting (the machine's own kernels, then the AVX2-only
box emulated with ``ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2``, then ``default`` / ``SSE41``), at 1 and
2 threads, and prints the largest difference of every AP against the first setting. Settings the CPU cannot
run (a capability above the hardware's) fall back to the hardware's kernels, which the table shows.

    .venv/bin/python benchmarks/isa_spread.py --data sim:test --frames 8 --precision fp32 [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SETTINGS: tuple[tuple[str, dict[str, str]], ...] = (
    ("native", {}),
    ("avx2", {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2"}),
    ("default", {"ATEN_CPU_CAPABILITY": "default", "ONEDNN_MAX_CPU_ISA": "SSE41"}),
)


def flat_metrics(result: dict) -> dict[str, float]:
    """Every AP of an eval result as name -> value."""
    out: dict[str, float] = {}
    for name, cls in result["classes"].items():
        for kind in ("ap_3d", "ap_bev"):
            for thr, value in cls.get(kind, {}).items():
                out[f"{name} {kind}@{thr}"] = value
        if "ap_center" in cls:
            out[f"{name} ap_center"] = cls["ap_center"]
    for bucket, value in result.get("length_breakdown", {}).items():
        out[f"length {bucket}"] = value
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default="fsd/weights/cpu.pt")
    p.add_argument("--data", default="sim:test")
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "auto"])
    p.add_argument("--threads", default="1,2")
    p.add_argument("--settings", default="native,avx2,default")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    wanted = args.settings.split(",")
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, env_extra in SETTINGS:
            if name not in wanted:
                continue
            for threads in (int(t) for t in args.threads.split(",")):
                out = Path(tmp) / f"{name}_{threads}.json"
                env = {**os.environ, **env_extra, "OMP_NUM_THREADS": str(threads)}
                cmd = [sys.executable, "-m", "fsd.cli", "eval", "--checkpoint", args.checkpoint,
                       "--data", args.data, "--frames", str(args.frames), "--precision", args.precision,
                       "--json", str(out)]  # fmt: skip
                subprocess.run(cmd, env=env, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
                result = json.loads(out.read_text())
                runs.append({"setting": name, "threads": threads, "machine": result.get("machine"),
                             "metrics": flat_metrics(result)})  # fmt: skip
    base = runs[0]["metrics"]
    print(
        f"{args.data}, {args.frames} frames, precision {args.precision}; differences against the first row\n"
    )
    print("| setting | threads | capability | max abs diff | metric |")
    print("|---|---|---|---|---|")
    worst = 0.0
    for run in runs:
        diffs = {k: abs(v - base[k]) for k, v in run["metrics"].items()}
        key = max(diffs, key=lambda k: diffs[k])
        worst = max(worst, diffs[key])
        run["max_abs_diff"] = diffs[key]
        cap = (run["machine"] or {}).get("cpu_capability", "?")
        print(f"| {run['setting']} | {run['threads']} | {cap} | {diffs[key]:.4f} | {key} |")
    print(f"\nlargest difference: {worst:.4f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"data": args.data, "frames": args.frames,
                                               "precision": args.precision, "runs": runs}, indent=2) + "\n")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
