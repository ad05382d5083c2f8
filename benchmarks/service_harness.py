"""Shared harness of the service suites (fuzz, overload, soak): a real worker process watched from outside.

The worker is ``python -m service.cli run`` on a free 127.0.0.1 port (peer, multicast scouting off), with
OMP_NUM_THREADS=1 and its log in a file. This process joins as a peer and records everything the worker
says: every DetectionsV1 and ErrorV1, and every periodic HealthV1, each checked for the counter identity
``received == processed + dropped + rejected + not_owned + queue_depth + in_flight``. The worker's RSS is
read from /proc. Every wait is bounded.
"""

from __future__ import annotations

import os
import platform
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from schemas import DetectionsV1, ErrorV1, HealthV1, SensorStatsV1  # noqa: E402
from service.demo import free_port  # noqa: E402
from service.settings import load_client_settings  # noqa: E402
from service.tools import query_health  # noqa: E402
from service.transport import open_session  # noqa: E402


def machine() -> str:
    """One line naming the machine: host, CPU model and torch's capability, cpus, load, python, torch."""
    import torch

    from fsd.ops.hardware import cpu_capability, cpu_model

    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    return (
        f"{platform.node()} {cpu_model()} ({cpu_capability()}), {os.cpu_count()} cpus (load {load}), "
        f"python {platform.python_version()}, torch {torch.__version__}"
    )


def utc_now() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")


def make_checkpoint(preset: str, path: Path, fg_cap: int, score_thresh: float | None = None) -> Path:
    """A seeded random-init checkpoint of preset with the foreground capped (bounded random-init inference).

    score_thresh, when given, replaces every score threshold (0 keeps random-init boxes, so detections hold
    boxes to compare).
    """
    import torch

    from fsd.config import PRESETS
    from fsd.detector import save_checkpoint
    from fsd.model.fsd import FSD

    base = PRESETS[preset]
    cfg = replace(base, grouping=replace(base.grouping, max_fg_per_class=fg_cap, max_groups=min(20, fg_cap)))
    if score_thresh is not None:
        cfg = replace(
            cfg,
            grouping=replace(cfg.grouping, score_thresh=(score_thresh,) * len(cfg.grouping.score_thresh)),
            test=replace(cfg.test, score_thresh=score_thresh, max_det=20),
        )
    torch.manual_seed(0)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(path, FSD(cfg), preset)
    return path


def rss_mib(pid: int) -> float:
    """Resident set size of a process, MiB (VmRSS of /proc/<pid>/status); NaN once it is gone."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return float("nan")
    m = re.search(r"^VmRSS:\s+(\d+) kB", text, re.MULTILINE)
    return int(m.group(1)) / 1024 if m else float("nan")


def identity_holds(s: SensorStatsV1) -> bool:
    """The counter identity of one sensor at one instant."""
    return s.received == s.processed + s.dropped + s.rejected + s.not_owned + s.queue_depth + s.in_flight


def idle_exact(s: SensorStatsV1) -> bool:
    """Once idle: received == processed + dropped + rejected + not_owned, nothing queued or in flight."""
    return (
        s.queue_depth == 0
        and s.in_flight == 0
        and s.received == s.processed + s.dropped + s.rejected + s.not_owned
    )


@dataclass
class Record:
    """What the watcher saw, appended from zenoh's callback threads (list.append is atomic)."""

    detections: list[tuple[float, int, DetectionsV1]] = field(
        default_factory=list
    )  # (monotonic s, wall ns, msg)
    errors: list[ErrorV1] = field(default_factory=list)
    health: list[HealthV1] = field(default_factory=list)
    invalid: list[str] = field(default_factory=list)  # outputs that did not validate against the schemas
    rss: list[tuple[float, float]] = field(default_factory=list)  # (s since start, MiB)

    def health_violations(self) -> int:
        """Periodic health records in which some sensor broke the counter identity."""
        return sum(1 for h in self.health if not all(identity_holds(s) for s in h.sensors))


class WorkerUnderTest:
    """A worker child process (``python -m service.cli run``) and a watching peer session."""

    def __init__(self, checkpoint: str, *args: str, log_path: Path, ready_timeout_s: float = 300.0):
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.worker_id = f"suite-{self.port}"
        self.log_path = log_path
        env = {k: v for k, v in os.environ.items() if not k.startswith("FSD_") and k != "ZENOH_CONFIG"}
        env["OMP_NUM_THREADS"] = "1"
        env["PYTHONPATH"] = str(ROOT)
        cmd = [sys.executable, "-m", "service.cli", "run", "--listen", self.endpoint]
        cmd += ["--worker-id", self.worker_id, "--checkpoint", checkpoint, *args]
        log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(log_path, "w") as log:
            self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        self.t0 = time.monotonic()
        self.record = Record()
        self.session = open_session(load_client_settings(connect=[self.endpoint], listen=[]))
        deadline = time.monotonic() + ready_timeout_s
        while not any(h.state == "ready" for h in query_health(self.session, self.worker_id, 1.0)):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.proc.kill()
                raise RuntimeError(f"worker did not become ready:\n{self.log()}")
        rec = self.record
        self._subs = [
            self.session.declare_subscriber("fsd/detections", lambda s: self._keep(s, DetectionsV1)),
            self.session.declare_subscriber("fsd/errors", lambda s: self._keep(s, ErrorV1)),
            self.session.declare_subscriber("fsd/health", lambda s: self._keep(s, HealthV1)),
        ]
        self._stop_rss = threading.Event()
        self._rss_thread: threading.Thread | None = None
        self.exit_code: int | None = None
        self.rss_ready_mib = rss_mib(self.proc.pid)
        rec.rss.append((0.0, self.rss_ready_mib))

    def _keep(self, sample, model) -> None:
        raw = sample.payload.to_bytes()
        try:
            msg = model.model_validate_json(raw)
        except Exception as exc:
            self.record.invalid.append(f"{model.__name__}: {exc}"[:300])
            return
        if isinstance(msg, DetectionsV1):
            self.record.detections.append((time.monotonic(), time.time_ns(), msg))
        elif isinstance(msg, ErrorV1):
            self.record.errors.append(msg)
        elif msg.worker_id == self.worker_id:
            self.record.health.append(msg)

    def sample_rss(self, period_s: float) -> None:
        """Sample the worker's RSS every period_s on a background thread (until stop())."""

        def loop() -> None:
            t_start = time.monotonic()
            while not self._stop_rss.wait(period_s):
                self.record.rss.append((time.monotonic() - t_start, rss_mib(self.proc.pid)))

        self.record.rss.clear()
        self.record.rss.append((0.0, rss_mib(self.proc.pid)))
        self._rss_thread = threading.Thread(target=loop, daemon=True)
        self._rss_thread.start()

    def alive(self) -> bool:
        return self.proc.poll() is None

    def health(self, timeout_s: float = 5.0) -> HealthV1:
        replies = query_health(self.session, self.worker_id, timeout_s)
        if not replies:
            raise RuntimeError("no health reply")
        return replies[0]

    def wait_idle(self, expected_received: int, timeout_s: float) -> tuple[HealthV1, bool]:
        """Poll health until every sensor is idle and the worker has received expected_received messages."""
        deadline = time.monotonic() + timeout_s
        while True:
            h = self.health()
            got = sum(s.received for s in h.sensors)
            idle = all(s.queue_depth == 0 and s.in_flight == 0 for s in h.sensors)
            if (idle and got >= expected_received) or time.monotonic() > deadline:
                return h, idle and got == expected_received
            time.sleep(0.25)

    def stop(self, timeout_s: float = 60.0) -> int:
        """SIGTERM, wait for the exit code (killed after timeout_s: then the code is the kill's)."""
        self._stop_rss.set()
        if self._rss_thread is not None:
            self._rss_thread.join(5)
        time.sleep(0.5)  # the last outputs
        for sub in self._subs:
            sub.undeclare()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            self.exit_code = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.exit_code = self.proc.wait(10)
        self.session.close()
        return self.exit_code

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def log_problems(self) -> list[str]:
        """Lines of the worker's log that show an unhandled exception, a callback error or an abort."""
        pats = ("Traceback", "Exception in", "terminate called", "Error in callback", "panicked", "Fatal")
        return [line for line in self.log().splitlines() if any(p in line for p in pats)]


def pct(values, q: float) -> float:
    import numpy as np

    return float(np.percentile(values, q)) if len(values) else float("nan")


def longest_gaps(
    detections: list[tuple[float, int, DetectionsV1]], sensors: list[str], t_start: float, t_end: float
) -> dict[str, float]:
    """Per sensor: the longest stretch (s) within [t_start, t_end] without a DetectionsV1 of it."""
    out = {}
    for sid in sensors:
        times = [t_start] + sorted(t for t, _, d in detections if d.sensor_id == sid) + [t_end]
        out[sid] = max(b - a for a, b in zip(times, times[1:], strict=False))
    return out


def real_sized_frames(files: list[Path] | None, sim_fallback: int = 4) -> tuple[list, str]:
    """Real-sized clouds in their sensor frame: `files`, else the KITTI scans of the real-data folder
    ($FSD_REAL_DATA; ~120k points each, ground at z = -1.73 m) if there are any, else sim (~100k).

    Returns (CloudFrame list, description). KITTI scans are published in the Velodyne frame (frame_id
    'sensor'): the worker is given z_offset 1.73 for each sensor. Simulated benchmark frames are canonical.
    """
    import numpy as np

    from fsd.data.real_data import KITTI_SCANS, real_data_files
    from service.tools import CloudFrame, file_frames

    paths = files if files is not None else real_data_files(KITTI_SCANS)
    if paths:
        frames = file_frames(list(paths), None, "sensor")
        what = f"{len(frames)} KITTI scans, {int(np.mean([len(f.points) for f in frames]))} points mean"
        return frames, what
    from fsd.sim import SimConfig, simulate_frame

    frames = []
    for i in range(sim_fallback):
        pts = np.asarray(simulate_frame(i, SimConfig.benchmark()).points, dtype=np.float32)[:, :4]
        frames.append(CloudFrame(np.ascontiguousarray(pts), "canonical"))
    return (
        frames,
        f"{len(frames)} simulated benchmark frames, {int(np.mean([len(f.points) for f in frames]))} points mean",
    )


@dataclass
class StreamResult:
    """One open-loop run: S sensors at rate Hz for duration s against one worker."""

    sensors: int
    rate_hz: float
    duration_s: float
    max_batch: int
    per_sensor: list[dict]
    rss: list[tuple[float, float]]
    rss_ready_mib: float
    health_records: int
    health_identity_broken: int
    exit_code: int | None
    alive_to_end: bool
    settled: bool
    log_problems: list[str]
    invalid_outputs: list[str]
    errors_v1: int
    infer_ms_p50: float
    infer_ms_max: float
    batch_size_mean: float
    publish_s: float
    log_path: str

    @property
    def every_sensor_served(self) -> bool:
        return all(r["processed"] > 0 for r in self.per_sensor)

    @property
    def counters_exact(self) -> bool:
        return self.settled and all(r["exact"] and r["received"] == r["sent"] for r in self.per_sensor)

    def rss_growth(self, window: float = 0.2) -> tuple[float, float, float]:
        """(reference MiB, last MiB, growth): medians of the RSS samples in the window just after warm-up
        (the 20-40% share of the run) and in the last 20%.

        Medians, not maxima: RSS swings by a few hundred MiB within each batch (the model's activations),
        so a window's maximum depends on where a sample happened to land in a batch.
        """
        import numpy as np

        vals = [v for _, v in self.rss if v == v]
        if len(vals) < 5:
            return float("nan"), float("nan"), float("nan")
        k = max(1, int(len(vals) * window))
        ref = float(np.median(vals[k : 2 * k]))
        last = float(np.median(vals[-k:]))
        return ref, last, last / ref - 1.0


def stream_run(
    checkpoint: str,
    frames: list,
    num_sensors: int,
    rate_hz: float,
    duration_s: float,
    max_batch: int,
    log_path: Path,
    rss_period_s: float = 0.5,
    extra_args: tuple[str, ...] = (),
) -> StreamResult:
    """Start a worker, publish num_sensors x rate_hz clouds for duration_s (BLOCK), drain, stop, report."""
    import json

    import numpy as np

    from service.tools import publish_clouds

    sensors = [f"s{i}" for i in range(num_sensors)]
    args = ["--sharding", "static", "--max-batch", str(max_batch), *extra_args]
    if any(f.frame_id == "sensor" for f in frames):
        args += ["--sensors", json.dumps([{"sensor_id": sid, "z_offset": 1.73} for sid in sensors])]
    w = WorkerUnderTest(checkpoint, *args, log_path=log_path)
    try:
        w.sample_rss(rss_period_s)
        count = max(1, int(round(duration_s * rate_hz)))
        by_sensor = {
            sid: frames[i % len(frames) :] + frames[: i % len(frames)] for i, sid in enumerate(sensors)
        }
        t0 = time.monotonic()
        report = publish_clouds(w.session, by_sensor, rate_hz, count, wait_subscriber_s=10, log=None)
        t1 = time.monotonic()
        total = sum(report.sent.values())
        h, settled = w.wait_idle(total, 300) if w.alive() else (None, False)
        t_end = time.monotonic()
        time.sleep(1.5)
        alive = w.alive()
    except BaseException:
        w.stop()
        raise
    code = w.stop()
    rec = w.record
    stats = {s.sensor_id: s for s in h.sensors} if h is not None else {}
    gaps = longest_gaps(rec.detections, sensors, t0, t_end)
    per_sensor = []
    for sid in sensors:
        s = stats.get(sid)
        ages = [(wall - d.stamp_ns) / 1e6 for _, wall, d in rec.detections if d.sensor_id == sid]
        per_sensor.append(
            {
                "sensor": sid,
                "sent": report.sent[sid],
                "received": s.received if s else 0,
                "processed": s.processed if s else 0,
                "dropped": s.dropped if s else 0,
                "rejected": s.rejected if s else 0,
                "detections": len(ages),
                "longest_gap_s": round(gaps[sid], 2),
                "age_ms_p50": round(pct(ages, 50), 1),
                "exact": bool(s is not None and idle_exact(s) and len(ages) == s.processed),
            }
        )
    infer = [d.timing.infer_ms for _, _, d in rec.detections]
    sizes = [d.timing.batch_size for _, _, d in rec.detections]
    return StreamResult(
        sensors=num_sensors,
        rate_hz=rate_hz,
        duration_s=duration_s,
        max_batch=max_batch,
        per_sensor=per_sensor,
        rss=list(rec.rss),
        rss_ready_mib=w.rss_ready_mib,
        health_records=len(rec.health),
        health_identity_broken=rec.health_violations(),
        exit_code=code,
        alive_to_end=alive,
        settled=settled,
        log_problems=w.log_problems(),
        invalid_outputs=list(rec.invalid),
        errors_v1=len(rec.errors),
        infer_ms_p50=pct(infer, 50),
        infer_ms_max=max(infer) if infer else float("nan"),
        batch_size_mean=float(np.mean(sizes)) if sizes else float("nan"),
        publish_s=t1 - t0,
        log_path=str(log_path),
    )
