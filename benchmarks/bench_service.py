"""Service benchmark: zenoh + codec + batching overhead, multi-sensor throughput/staleness, max-batch effect.

Every run starts a real worker process (``python -m service.cli run``) on a free 127.0.0.1 port and talks
to it from this process over zenoh (peer, multicast off). Three parts:

1. overhead: closed loop, one 100k-point cloud at a time; overhead = (detections received - cloud stamp)
   minus the worker's model time, i.e. encode + zenoh both ways + decode + batching + convert + publish.
2. sensors: 1, 2 and 4 sensors at 10 Hz each for --duration s: processed frames/s, drop ratio, age p50/p99.
3. batch: 4 sensors at 10 Hz with max_batch 1, 2, 4: processed frames/s and model ms per batch.

Prints a table and writes JSON (default runs/bench_service.json). Example:
    .venv/bin/python benchmarks/bench_service.py --duration 10 --out runs/bench_service.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fsd.ops.hardware import machine_info  # noqa: E402
from schemas import DetectionsV1, LatencyV1  # noqa: E402
from service.codec import encode_cloud  # noqa: E402
from service.demo import free_port  # noqa: E402
from service.settings import load_client_settings  # noqa: E402
from service.tools import CloudFrame, publish_clouds, query_health, sim_frames, wait_matching  # noqa: E402
from service.transport import MSGPACK, open_session  # noqa: E402


def make_checkpoint(preset: str, path: Path, fg_cap: int) -> Path:
    """A seeded random-init checkpoint of preset with foreground capped (keeps random-init inference bounded)."""
    import torch

    from fsd.config import PRESETS
    from fsd.detector import save_checkpoint
    from fsd.model.fsd import FSD

    base = PRESETS[preset]
    cfg = replace(base, grouping=replace(base.grouping, max_fg_per_class=fg_cap, max_groups=min(50, fg_cap)))
    torch.manual_seed(0)
    save_checkpoint(path, FSD(cfg), preset)
    return path


class Worker:
    """A worker child process and a client session to it."""

    def __init__(self, checkpoint: str, device: str, *args: str):
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.worker_id = f"bench-{self.port}"
        env = {k: v for k, v in os.environ.items() if not k.startswith("FSD_")}
        cmd = [
            sys.executable,
            "-m",
            "service.cli",
            "run",
            "--listen",
            self.endpoint,
            "--worker-id",
            self.worker_id,
        ]
        cmd += ["--checkpoint", checkpoint, "--device", device, *args]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stderr=subprocess.DEVNULL)
        time.sleep(1.0)
        self.session = open_session(load_client_settings(connect=[self.endpoint], listen=[]))
        deadline = time.monotonic() + 300
        while not any(h.state == "ready" for h in query_health(self.session, self.worker_id, 1.0)):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("worker did not become ready")
        self.dets: queue.Queue = queue.Queue()
        self.lats: queue.Queue = queue.Queue()
        t_recv = time.time_ns
        self._subs = [
            self.session.declare_subscriber(
                "fsd/detections",
                lambda s: self.dets.put((t_recv(), DetectionsV1.model_validate_json(s.payload.to_bytes()))),
            ),
            self.session.declare_subscriber(
                "fsd/latency", lambda s: self.lats.put(LatencyV1.model_validate_json(s.payload.to_bytes()))
            ),
        ]

    def health(self):
        (h,) = query_health(self.session, self.worker_id, 2.0)
        return h

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.session.close()


def drain(q: queue.Queue) -> list:
    out = []
    while True:
        try:
            out.append(q.get_nowait())
        except queue.Empty:
            return out


def pct(values, q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


def bench_overhead(
    checkpoint: str, device: str, num_points: int, frames: int, worker_args: tuple[str, ...] = ()
) -> dict:
    """Closed loop: end-to-end minus model time for num_points clouds, batch 1, no batching wait."""
    rng = np.random.default_rng(0)
    cloud = np.concatenate(
        [rng.uniform([-70, -70, -0.1, 0], [70, 70, 0.1, 1], (num_points - 5000, 4)),
         rng.uniform([10, -1, 0, 0], [14.5, 1, 1.6, 1], (5000, 4))]
    ).astype(np.float32)  # fmt: skip
    w = Worker(
        checkpoint,
        device,
        "--max-batch",
        "1",
        "--max-wait-ms",
        "0",
        "--warmup-points",
        str(num_points),
        *worker_args,
    )
    try:
        pub = w.session.declare_publisher(
            "lidar/bench/points",
            encoding=MSGPACK,
            congestion_control=__import__("zenoh").CongestionControl.BLOCK,
        )
        wait_matching([pub], 10)
        e2e, infer, service, decode, queued, publish = [], [], [], [], [], []
        for seq in range(frames + 2):
            stamp = time.time_ns()
            pub.put(encode_cloud(cloud, "bench", "f", stamp, seq))
            t_recv, det = w.dets.get(timeout=120)
            lat = w.lats.get(timeout=10)
            if seq < 2:
                continue  # first frames warm caches
            e2e.append((t_recv - stamp) / 1e6)
            infer.append(det.timing.infer_ms)
            service.append(lat.service_ms)
            decode.append(lat.decode_ms)
            queued.append(lat.queue_ms)
            publish.append(lat.publish_ms)
        overhead = np.array(e2e) - np.array(infer)
        return {
            "points": num_points,
            "frames": frames,
            "e2e_ms_p50": pct(e2e, 50),
            "infer_ms_p50": pct(infer, 50),
            "overhead_ms_p50": pct(overhead, 50),
            "overhead_ms_p99": pct(overhead, 99),
            "in_worker_overhead_ms_p50": pct(np.array(service) - np.array(infer), 50),
            "decode_ms_p50": pct(decode, 50),
            "queue_ms_p50": pct(queued, 50),
            "publish_ms_p50": pct(publish, 50),
        }
    finally:
        w.close()


def bench_stream(
    checkpoint: str,
    device: str,
    clouds: list[CloudFrame],
    sensors: int,
    rate: float,
    duration: float,
    max_batch: int,
) -> dict:
    """Open loop: sensors x rate Hz for duration s; processed fps, drops, age percentiles."""
    w = Worker(checkpoint, device, "--max-batch", str(max_batch), "--max-wait-ms", "10")
    try:
        frames = {f"s{i}": clouds[i::sensors] or clouds for i in range(sensors)}
        count = int(duration * rate)
        stop = threading.Event()
        t0 = time.monotonic()
        publish_clouds(w.session, frames, rate, count, wait_subscriber_s=10, stop=stop, log=None)
        deadline = time.monotonic() + 120
        while True:
            h = w.health()
            if all(s.queue_depth == 0 and s.in_flight == 0 for s in h.sensors) or time.monotonic() > deadline:
                break
            time.sleep(0.2)
        elapsed = time.monotonic() - t0
        lats = drain(w.lats)
        received = sum(s.received for s in h.sensors)
        processed = sum(s.processed for s in h.sensors)
        dropped = sum(s.dropped for s in h.sensors)
        return {
            "sensors": sensors,
            "rate_hz": rate,
            "max_batch": max_batch,
            "published": count * sensors,
            "received": received,
            "processed": processed,
            "dropped": dropped,
            "drop_ratio": dropped / max(1, received),
            "processed_fps": processed / elapsed,
            "age_ms_p50": pct([m.age_ms for m in lats], 50),
            "age_ms_p99": pct([m.age_ms for m in lats], 99),
            "queue_ms_p50": pct([m.queue_ms for m in lats], 50),
            "infer_ms_p50": pct([m.infer_ms for m in lats], 50),
            "batch_size_mean": float(np.mean([m.batch_size for m in lats])) if lats else float("nan"),
        }
    finally:
        w.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", help="checkpoint path; default: a seeded random-init of --preset")
    parser.add_argument("--preset", default="cpu", help="preset for the default checkpoint")
    parser.add_argument(
        "--fg-cap", type=int, default=500, help="foreground cap per class of the default checkpoint"
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--points", type=int, default=100_000, help="points per cloud in the overhead part")
    parser.add_argument("--overhead-frames", type=int, default=20)
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per streaming configuration")
    parser.add_argument("--rate", type=float, default=10.0)
    parser.add_argument(
        "--stream-points", type=int, default=20_000, help="points per simulated streaming cloud"
    )
    parser.add_argument("--parts", default="overhead,sensors,batch")
    parser.add_argument(
        "--worker-args",
        default="",
        help="extra `fsd-service run` flags for the overhead part's worker (one string)",
    )
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_service.json")
    args = parser.parse_args(argv)

    ckpt = args.checkpoint
    if ckpt is None:
        (ROOT / "runs").mkdir(exist_ok=True)
        ckpt = str(make_checkpoint(args.preset, ROOT / "runs" / f"bench_{args.preset}.pt", args.fg_cap))
    parts = set(args.parts.split(","))
    result = {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": {**machine_info(), "host": platform.node(), "cpus": os.cpu_count()},
        "device": args.device,
        "checkpoint": ckpt,
    }
    if "overhead" in parts:
        r = bench_overhead(
            ckpt, args.device, args.points, args.overhead_frames, tuple(args.worker_args.split())
        )
        result["overhead"] = r
        print(f"\n== service overhead, {r['points']} points, {r['frames']} frames, closed loop (ms) ==")
        print(f"e2e p50 {r['e2e_ms_p50']:.2f} | model p50 {r['infer_ms_p50']:.2f} | overhead p50 "
              f"{r['overhead_ms_p50']:.2f} p99 {r['overhead_ms_p99']:.2f} | in-worker {r['in_worker_overhead_ms_p50']:.2f}"
              f" | decode {r['decode_ms_p50']:.2f} | queue {r['queue_ms_p50']:.2f} | publish {r['publish_ms_p50']:.2f}")  # fmt: skip
    clouds = sim_frames(0, 8, args.stream_points) if parts & {"sensors", "batch"} else []
    header = f"{'sensors':>7} {'batch':>5} {'pub':>5} {'proc':>5} {'drop%':>6} {'fps':>6} {'age p50':>8} {'age p99':>8} {'model':>7} {'bs':>4}"

    def row(r: dict) -> str:
        return (
            f"{r['sensors']:>7} {r['max_batch']:>5} {r['published']:>5} {r['processed']:>5} {100 * r['drop_ratio']:>6.1f}"
            f" {r['processed_fps']:>6.2f} {r['age_ms_p50']:>8.1f} {r['age_ms_p99']:>8.1f} {r['infer_ms_p50']:>7.1f}"
            f" {r['batch_size_mean']:>4.2f}"
        )

    if "sensors" in parts:
        print(
            f"\n== throughput / staleness at {args.rate:g} Hz per sensor, {args.stream_points} points ==\n{header}"
        )
        result["sensors"] = []
        for n in (1, 2, 4):
            r = bench_stream(ckpt, args.device, clouds, n, args.rate, args.duration, max_batch=4)
            result["sensors"].append(r)
            print(row(r), flush=True)
    if "batch" in parts:
        print(f"\n== max batch size, 4 sensors at {args.rate:g} Hz ==\n{header}")
        result["batch"] = []
        for b in (1, 2, 4):
            r = bench_stream(ckpt, args.device, clouds, 4, args.rate, args.duration, max_batch=b)
            result["batch"].append(r)
            print(row(r), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
