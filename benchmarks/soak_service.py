"""R4 soak (issue 13): 4 sensors x 10 Hz of real-sized clouds for 30 minutes; RSS flat, no exceptions, exact.

A real worker process (``python -m service.cli run``, the shipped ``cpu`` weights, ``--max-batch 4``,
OMP_NUM_THREADS=1) gets 4 sensors x 10 Hz of the KITTI scans beside the repository (~120k points, Velodyne
frame, z_offset 1.73 per sensor; simulated ~100k-point frames if they are missing) for --duration s
(default 1800), published with BLOCK from this process; on a CPU this is above capacity, so the inbox
drops most clouds. Checks:
  - RSS flat within 5%: the median RSS over the last 20% of the run is within --rss-tolerance of the median
    just after warm-up (the 20-40% window); the RSS curve (sampled every --rss-period s) goes to --png;
  - 0 unhandled exceptions: no traceback / callback error / abort in the worker's log, no ErrorV1
    (an inference failure publishes one), no output that fails its schema, exit code 0 on SIGTERM;
  - counters exact: received == sent and received == processed + dropped + rejected + not_owned per sensor
    once idle, one DetectionsV1 per processed cloud, every periodic HealthV1 obeys the identity.

The full run (30 minutes):
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/soak_service.py
A 60-second smoke of the script (not the soak):
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/soak_service.py --duration 60 --rss-period 1 \\
        --png runs/soak_rss_smoke_60s.png --out runs/soak_smoke.json
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from service_harness import ROOT, StreamResult, machine, real_sized_frames, stream_run, utc_now  # noqa: E402


def plot_rss(r: StreamResult, path: Path, title: str, tolerance: float) -> None:
    """The worker's RSS over the run, with the two median windows of the flatness check."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ref, last, growth = r.rss_growth()
    t = [x for x, _ in r.rss]
    v = [y for _, y in r.rss]
    unit, scale = ("min", 60.0) if r.duration_s >= 600 else ("s", 1.0)
    fig, ax = plt.subplots(figsize=(8, 3.6), dpi=110)
    ax.plot([x / scale for x in t], v, lw=0.8, color="tab:blue", label="worker RSS")
    n, k = len(t), max(1, int(len(t) * 0.2))
    if n >= 5:
        ax.hlines(
            ref,
            t[k] / scale,
            t[2 * k - 1] / scale,
            colors="tab:green",
            lw=2,
            label=f"median after warm-up {ref:.0f} MiB",
        )
        ax.hlines(last, t[-k] / scale, t[-1] / scale, colors="tab:red", lw=2, label=f"median last 20% {last:.0f} MiB ({100 * growth:+.1f}%)")  # fmt: skip
        ax.axhspan(ref * (1 - tolerance), ref * (1 + tolerance), color="tab:green", alpha=0.08, label=f"±{100 * tolerance:g}%")  # fmt: skip
    ax.set_xlabel(f"time since the worker was ready ({unit})")
    ax.set_ylabel("RSS (MiB)")
    ax.set_ylim(bottom=0)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=1800.0, help="seconds of publishing")
    parser.add_argument("--rate", type=float, default=10.0, help="Hz per sensor")
    parser.add_argument("--sensors", type=int, default=4)
    parser.add_argument("--max-batch", type=int, default=4)
    parser.add_argument("--rss-period", type=float, default=5.0, help="RSS sampling period, s")
    parser.add_argument("--rss-tolerance", type=float, default=0.05, help="allowed RSS growth (0.05: 5%%)")
    parser.add_argument("--checkpoint", default="cpu", help="checkpoint path or preset (default shipped cpu)")
    parser.add_argument("--files", type=Path, nargs="*", help="cloud files (default: the KITTI scans)")
    parser.add_argument("--png", type=Path, default=ROOT / "docs" / "soak_rss.png")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "soak_service.json")
    args = parser.parse_args(argv)

    frames, what = real_sized_frames(args.files)
    started = utc_now()
    print(f"R4 soak, {started}; {machine()}; clouds: {what}; checkpoint {args.checkpoint}", flush=True)
    r = stream_run(
        args.checkpoint, frames, args.sensors, args.rate, args.duration, args.max_batch,
        log_path=ROOT / "runs" / "soak_worker.log", rss_period_s=args.rss_period,
    )  # fmt: skip
    ref, last, growth = r.rss_growth()
    checks = {
        "rss_flat": growth <= args.rss_tolerance,
        "no_unhandled_exceptions": not r.log_problems and r.errors_v1 == 0 and not r.invalid_outputs,
        "clean_exit": r.alive_to_end and r.exit_code == 0,
        "counters_exact": r.counters_exact,
        "health_identity": r.health_identity_broken == 0,
        "every_sensor_served": r.every_sensor_served,
    }
    ok = all(checks.values())
    rss = [x for _, x in r.rss if x == x]
    sent = sum(p["sent"] for p in r.per_sensor)
    kind = "soak" if args.duration >= 1800 else f"{args.duration:g} s smoke, not the 30-minute soak"
    print(
        f"\n== R4 {kind}: {r.sensors} sensors x {r.rate_hz:g} Hz, {sent} clouds in {r.publish_s:.0f} s; "
        f"model {r.infer_ms_p50:.0f} ms p50 per batch of {r.batch_size_mean:.2f} =="
    )
    print(f"{'sensor':<7} {'sent':>6} {'recv':>6} {'proc':>5} {'drop':>6} {'rej':>4} {'dets':>5} {'gap s':>6} {'exact':>5}")  # fmt: skip
    for p in r.per_sensor:
        print(
            f"{p['sensor']:<7} {p['sent']:>6} {p['received']:>6} {p['processed']:>5} {p['dropped']:>6} "
            f"{p['rejected']:>4} {p['detections']:>5} {p['longest_gap_s']:>6.2f} {'yes' if p['exact'] else 'NO':>5}"
        )
    print(
        f"RSS MiB: ready {r.rss_ready_mib:.0f}, peak {max(rss):.0f}, median after warm-up {ref:.0f} -> last 20% "
        f"{last:.0f} ({100 * growth:+.1f}%, {len(rss)} samples every {args.rss_period:g} s) | ErrorV1 "
        f"{r.errors_v1} | log problems {len(r.log_problems)} | health records {r.health_records}, identity "
        f"broken {r.health_identity_broken} | exit {r.exit_code}"
    )
    print("PASS" if ok else f"FAIL: {', '.join(k for k, v in checks.items() if not v)}")
    title = (
        f"R4 {kind}: worker RSS\n{r.sensors} sensors x {r.rate_hz:g} Hz, {what}, checkpoint "
        f"{args.checkpoint}; {started}"
    )
    plot_rss(r, args.png, title, args.rss_tolerance)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {"started": started, "machine": machine(), "clouds": what, "kind": kind, "checks": checks,
             "rss_ref_mib": ref, "rss_last_mib": last, "rss_growth": growth, "result": asdict(r)},
            indent=2,
        ) + "\n"
    )  # fmt: skip
    print(f"wrote {args.png} and {args.out}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
