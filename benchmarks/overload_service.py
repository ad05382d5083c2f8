"""R2 overload (issue 13): 4 and 6 sensors publishing above the worker's capacity: bounded, fair, exact.

A real worker process (``python -m service.cli run``, the shipped ``cpu`` weights, ``--max-batch 4``,
OMP_NUM_THREADS=1) gets S sensors x --rate Hz of real-sized clouds (the KITTI scans beside the repository,
~120k points, in the Velodyne frame with z_offset 1.73 per sensor; simulated ~100k-point frames if they are
missing) for --duration s, published with BLOCK from this process. The model does a few clouds per second,
so most clouds are dropped by the latest-wins inbox. Checks:
  - RSS bounded: the median of the worker's RSS (sampled every 0.5 s) over the last 20% of the run is
    within 5% of its median just after warm-up (the 20-40% window); the peak is reported too;
  - every sensor served: each has detections, and its longest gap is at most
    ceil(S / max_batch) x the slowest batch + 1 s (the inbox serves least-recently-served first);
  - counters exact: received == sent and received == processed + dropped + rejected + not_owned per sensor
    once idle, one DetectionsV1 per processed cloud, every periodic HealthV1 obeys the identity;
  - the worker survives and exits 0 on SIGTERM, with no traceback in its log.

Example (the issue asks for 60 s per configuration):
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/overload_service.py --duration 60
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from service_harness import ROOT, StreamResult, machine, real_sized_frames, stream_run, utc_now  # noqa: E402


def verdict(r: StreamResult) -> tuple[bool, dict]:
    ref, last, growth = r.rss_growth()
    gap_bound = math.ceil(r.sensors / r.max_batch) * r.infer_ms_max / 1e3 + 1.0
    worst_gap = max(p["longest_gap_s"] for p in r.per_sensor)
    checks = {
        "rss_bounded": growth <= 0.05,
        "every_sensor_served": r.every_sensor_served,
        "gap_within_bound": worst_gap <= gap_bound,
        "counters_exact": r.counters_exact,
        "health_identity": r.health_identity_broken == 0,
        "clean_exit": r.alive_to_end and r.exit_code == 0 and not r.log_problems,
        "no_errors_or_invalid": r.errors_v1 == 0 and not r.invalid_outputs,
    }
    info = {"rss_ref_mib": ref, "rss_last_mib": last, "rss_growth": growth, "gap_bound_s": gap_bound}
    return all(checks.values()), {**checks, **info}


def print_result(r: StreamResult, ok: bool, v: dict) -> None:
    rss = [x for _, x in r.rss if x == x]
    sent = sum(p["sent"] for p in r.per_sensor)
    print(
        f"\n== {r.sensors} sensors x {r.rate_hz:g} Hz for {r.duration_s:g} s, max_batch {r.max_batch}: "
        f"{sent} clouds sent in {r.publish_s:.1f} s; model {r.infer_ms_p50:.0f} ms p50 / {r.infer_ms_max:.0f} ms "
        f"max per batch, {r.batch_size_mean:.2f} clouds per batch =="
    )
    print(f"{'sensor':<7} {'sent':>5} {'recv':>5} {'proc':>5} {'drop':>5} {'rej':>4} {'dets':>5} {'gap s':>6} {'age p50 ms':>10} {'exact':>5}")  # fmt: skip
    for p in r.per_sensor:
        print(
            f"{p['sensor']:<7} {p['sent']:>5} {p['received']:>5} {p['processed']:>5} {p['dropped']:>5} "
            f"{p['rejected']:>4} {p['detections']:>5} {p['longest_gap_s']:>6.2f} {p['age_ms_p50']:>10.0f} "
            f"{'yes' if p['exact'] else 'NO':>5}"
        )
    print(
        f"RSS MiB: ready {r.rss_ready_mib:.0f}, peak {max(rss):.0f}, end {rss[-1]:.0f}; median after warm-up "
        f"{v['rss_ref_mib']:.0f} -> last 20% {v['rss_last_mib']:.0f} ({100 * v['rss_growth']:+.1f}%, "
        f"{len(rss)} samples) | gap bound {v['gap_bound_s']:.1f} s | health records {r.health_records}, "
        f"identity broken {r.health_identity_broken} | exit {r.exit_code}, log problems {len(r.log_problems)}"
    )
    failed = [k for k, val in v.items() if val is False]
    print("PASS" if ok else f"FAIL: {', '.join(failed)}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0, help="seconds per configuration")
    parser.add_argument("--rate", type=float, default=10.0, help="Hz per sensor")
    parser.add_argument("--sensors", default="4,6", help="sensor counts, comma list")
    parser.add_argument("--max-batch", type=int, default=4)
    parser.add_argument("--checkpoint", default="cpu", help="checkpoint path or preset (default shipped cpu)")
    parser.add_argument("--files", type=Path, nargs="*", help="cloud files (default: the KITTI scans)")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "overload_service.json")
    args = parser.parse_args(argv)

    frames, what = real_sized_frames(args.files)
    started = utc_now()
    print(f"R2 overload, {started}; {machine()}; clouds: {what}; checkpoint {args.checkpoint}")
    results, all_ok = [], True
    for n in (int(x) for x in args.sensors.split(",")):
        r = stream_run(
            args.checkpoint, frames, n, args.rate, args.duration, args.max_batch,
            log_path=ROOT / "runs" / f"overload_worker_{n}.log",
        )  # fmt: skip
        ok, v = verdict(r)
        all_ok &= ok
        print_result(r, ok, v)
        results.append({"result": asdict(r), "verdict": v, "passed": ok})
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps({"started": started, "machine": machine(), "clouds": what, "runs": results}, indent=2)
        + "\n"
    )
    print(f"\nwrote {args.out}")
    return 0 if all_ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
