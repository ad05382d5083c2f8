"""The service's companion tools: cloud publisher (sim or files), live echo of outputs, health query.

Clouds are published with BLOCK congestion control (reference/zenoh.md §1.6: DROP loses multi-MB
fragmented messages through a router); the tools join the bus as peers connecting to the worker's
endpoint unless told otherwise (``ClientSettings``).
"""

from __future__ import annotations

import itertools
import queue
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, TextIO

import numpy as np
import zenoh

from schemas import CANONICAL_FRAME_ID, DetectionsV1, ErrorV1, HealthV1, LatencyV1, MountV1
from service.codec import encode_cloud
from service.settings import ClientSettings, StartupError
from service.transport import MSGPACK, open_session

# ------------------------------------------------------------------------------------------------ sources


@dataclass(frozen=True)
class CloudFrame:
    """One cloud to publish: points [N, 4] float32 (x, y, z, intensity) in frame_id."""

    points: np.ndarray
    frame_id: str


def sim_frames(seed: int, num_frames: int = 8, max_points: int | None = None) -> list[CloudFrame]:
    """num_frames simulated clouds (canonical frame, ground at z = 0), seeds seed, seed + 1, ...

    max_points keeps a random subset of each cloud (a quick way to make small clouds).
    """
    from fsd.sim import SimConfig, simulate_frame

    cfg = SimConfig.training()
    out = []
    for i in range(num_frames):
        pts = np.asarray(simulate_frame(seed + i, cfg).points, dtype=np.float32)[:, :4]
        if max_points is not None and len(pts) > max_points:
            keep = np.random.default_rng(seed + i).choice(len(pts), max_points, replace=False)
            pts = pts[np.sort(keep)]
        out.append(CloudFrame(np.ascontiguousarray(pts), CANONICAL_FRAME_ID))
    return out


def file_frames(
    paths: list[Path], fmt: str | None = None, frame: Literal["canonical", "sensor"] = "canonical"
) -> list[CloudFrame]:
    """Clouds read with fsd's readers (KITTI / AV2 / nuScenes / PCD / npy / bin).

    frame 'canonical' publishes the reader's canonical points (ground at z = 0, frame_id 'canonical');
    'sensor' moves them back into the file's own frame (frame_id 'sensor'), so the worker needs that
    sensor's z offset or extrinsic in its settings.
    """
    from fsd.structures import transform_points
    from fsd.tasks import read_input

    out = []
    for path in paths:
        fr = read_input(path, fmt)  # a missing or unreadable file: a one-line UserError (fsd.errors)
        pts = np.asarray(fr.points, dtype=np.float32)[:, :4]
        if frame == "sensor":
            out.append(CloudFrame(transform_points(pts, fr.sensor_from_canonical), "sensor"))
        else:
            out.append(CloudFrame(pts, CANONICAL_FRAME_ID))
    if not out:
        raise StartupError("no input files given (use --files PATH ...)")
    return out


# ---------------------------------------------------------------------------------------------- publisher


@dataclass(frozen=True)
class PublishReport:
    """What a publish run sent: clouds per sensor and the put() time, ms."""

    sent: dict[str, int]
    put_ms_p50: float
    put_ms_max: float


def wait_matching(publishers: list, timeout_s: float) -> bool:
    """Wait until every publisher has a matching subscriber (or timeout); returns whether they all do."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if all(p.matching_status.matching for p in publishers):
            return True
        time.sleep(0.02)
    return False


def publish_clouds(
    session: zenoh.Session,
    frames: dict[str, list[CloudFrame]],
    rate_hz: float,
    count: int,
    key_template: str = "lidar/{sensor}/points",
    wait_subscriber_s: float = 10.0,
    stop: threading.Event | None = None,
    log: TextIO | None = sys.stderr,
) -> PublishReport:
    """Publish count sweeps per sensor (0: until stop) at rate_hz (0: as fast as possible), BLOCK.

    frames maps sensor_id -> clouds, cycled; every sensor publishes at each tick, stamp = wall clock,
    seq counting from 0 per sensor.
    """
    stop = stop or threading.Event()
    pubs = {
        sid: session.declare_publisher(
            key_template.format(sensor=sid),
            encoding=MSGPACK,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.DATA,
        )
        for sid in frames
    }
    if wait_subscriber_s > 0 and not wait_matching(list(pubs.values()), wait_subscriber_s):
        if log:
            print(
                f"fsd-service publish: no subscriber after {wait_subscriber_s:g} s; publishing anyway",
                file=log,
            )
    period = 1.0 / rate_hz if rate_hz > 0 else 0.0
    cycles = {sid: itertools.cycle(fr) for sid, fr in frames.items()}
    sent = dict.fromkeys(frames, 0)
    put_ms: list[float] = []
    t_next = time.monotonic()
    for seq in itertools.count():
        if (count and seq >= count) or stop.is_set():
            break
        for sid, pub in pubs.items():
            fr = next(cycles[sid])
            payload = encode_cloud(fr.points, sid, fr.frame_id, time.time_ns(), seq)
            t0 = time.perf_counter()
            pub.put(payload)
            put_ms.append((time.perf_counter() - t0) * 1e3)
            sent[sid] += 1
        if log and (seq + 1) % max(1, int(rate_hz or 10)) == 0:
            print(f"fsd-service publish: {seq + 1} sweeps per sensor sent", file=log, flush=True)
        t_next += period
        delay = t_next - time.monotonic()
        if delay > 0:
            stop.wait(delay)
        else:
            t_next = time.monotonic()
    for pub in pubs.values():
        pub.undeclare()
    arr = np.asarray(put_ms) if put_ms else np.zeros(1)
    return PublishReport(sent, float(np.median(arr)), float(arr.max()))


def run_publish(
    settings: ClientSettings,
    sensors: list[str],
    source: Literal["sim", "files"],
    files: list[Path],
    fmt: str | None,
    frame: Literal["canonical", "sensor"],
    rate_hz: float,
    count: int,
    seed: int,
    max_points: int | None,
    wait_subscriber_s: float,
) -> int:
    """``fsd-service publish``: build the clouds, open the session, publish, report. Exit code."""
    if source == "sim":
        frames = {sid: sim_frames(seed + 1000 * i, 8, max_points) for i, sid in enumerate(sensors)}
    else:
        shared = file_frames(files, fmt, frame)
        frames = dict.fromkeys(sensors, shared)
    sizes = {sid: int(np.mean([len(f.points) for f in fr])) for sid, fr in frames.items()}
    print(
        f"fsd-service publish: sensors {sizes} (mean points), {rate_hz:g} Hz, count {count or 'inf'}",
        file=sys.stderr,
    )
    stop = threading.Event()
    _stop_on_signals(stop)
    with open_session(settings) as session:
        report = publish_clouds(
            session, frames, rate_hz, count, wait_subscriber_s=wait_subscriber_s, stop=stop
        )
    print(
        f"fsd-service publish: sent {report.sent}; put p50 {report.put_ms_p50:.2f} ms, max {report.put_ms_max:.2f} ms",
        file=sys.stderr,
    )
    return 0


def _stop_on_signals(stop: threading.Event) -> None:
    import signal

    def handler(signum, _frame):
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)


# --------------------------------------------------------------------------------------------------- echo


class OutputListener:
    """Subscribes to a worker's outputs and queues decoded messages (callbacks only decode and enqueue)."""

    def __init__(self, session: zenoh.Session, keys: dict[str, str] | None = None):
        keys = keys or {"detections": "fsd/detections", "latency": "fsd/latency", "health": "fsd/health"}
        keys.setdefault("errors", "fsd/errors")
        models = {"detections": DetectionsV1, "latency": LatencyV1, "health": HealthV1, "errors": ErrorV1}
        self.messages: queue.Queue = queue.Queue()
        self._subs = []
        for kind, key in keys.items():
            model = models[kind]

            def callback(sample, kind=kind, model=model):
                try:
                    self.messages.put((kind, model.model_validate_json(sample.payload.to_bytes())))
                except Exception as exc:  # a foreign message on our keys: show it, do not crash
                    self.messages.put(("invalid", f"{sample.key_expr}: {exc}"))

            self._subs.append(session.declare_subscriber(key, callback))

    def get(self, timeout_s: float):
        """Next (kind, message), or None after timeout_s."""
        try:
            return self.messages.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs = []


#: Column header of format_detections' rows (echo and demo print it above their live tables).
DETECTIONS_HEADER = (
    f"{'sensor':<10} {'seq':>6} {'boxes':>5}  {'age_ms':>8} {'infer_ms':>8} {'batch':>5}  classes"
)


class DetectionPairs:
    """Pairs each DetectionsV1 with its LatencyV1 (separate publishers: either may arrive first).

    add() returns (detections, latency) once both of a (sensor_id, seq) are in, else None; at most
    ``limit`` unpaired messages are held (the oldest goes first).
    """

    def __init__(self, limit: int = 1000) -> None:
        self.limit = limit
        self.pending: dict = {}

    def add(self, kind: str, msg) -> tuple[DetectionsV1, LatencyV1] | None:
        ident = (msg.sensor_id, msg.seq)
        other = self.pending.pop((ident, "latency" if kind == "detections" else "detections"), None)
        if other is None:
            self.pending[(ident, kind)] = msg
            if len(self.pending) > self.limit:
                self.pending.pop(next(iter(self.pending)))
            return None
        return (msg, other) if kind == "detections" else (other, msg)


def format_detections(msg: DetectionsV1, latency: LatencyV1 | None = None) -> str:
    """One table row for a DetectionsV1."""
    counts = Counter(b.label for b in msg.boxes)
    classes = " ".join(f"{k}:{v}" for k, v in sorted(counts.items())) or "-"
    age = f"{latency.age_ms:8.1f}" if latency is not None else "       -"
    t = msg.timing
    return f"{msg.sensor_id:<10} {msg.seq:>6} {len(msg.boxes):>5}  {age} {t.infer_ms:8.1f} {t.batch_size:>5}  {classes}"


def format_health(msg: HealthV1) -> str:
    """One line for a HealthV1."""
    totals = {
        k: sum(getattr(s, k) for s in msg.sensors) for k in ("received", "processed", "dropped", "rejected")
    }
    return (
        f"[health] {msg.worker_id} {msg.state}/{msg.diagnostic.level} up {msg.uptime_s:.0f}s "
        f"recv {totals['received']} proc {totals['processed']} drop {totals['dropped']} rej {totals['rejected']}"
    )


def format_mount(worker_id: str, sensor_id: str, mount: MountV1, reason: bool = True) -> str:
    """One line for a sensor's MountV1: source, status, held / applied, height, roll, pitch, intensity scale.

    Height is shown to 1 cm and angles to 0.1 deg (an ok estimate refined once a period reads the same);
    reason=False leaves out the reason (its numbers move with every refit), which is what echo compares.
    """

    def num(value: float | None, unit: str, signed: bool = False) -> str:
        return "-" if value is None else f"{value:+.1f}{unit}" if signed else f"{value:.2f}{unit}"

    use = "applied" if mount.applied else "identity"
    if mount.held:
        use = "held: the last ok transform stays applied"
    line = (
        f"[mount] {worker_id} {sensor_id}: {mount.source} {mount.status}, {use}; height "
        f"{num(mount.height_m, ' m')}, roll {num(mount.roll_deg, ' deg', True)}, pitch "
        f"{num(mount.pitch_deg, ' deg', True)}, intensity /{mount.intensity_scale:g}"
    )
    return line + (f" ({mount.reason})" if reason and mount.reason else "")


def run_echo(
    settings: ClientSettings, count: int, duration_s: float, show_health: bool, out: TextIO = sys.stdout
) -> int:
    """``fsd-service echo``: print a live table of detections (+ health, errors) until count or duration.

    With health shown, each sensor's mount (``format_mount``) is printed when it first appears in a health
    record and again only when it changes, not with every record.
    """
    stop = threading.Event()
    _stop_on_signals(stop)
    with open_session(settings) as session:
        listener = OutputListener(session)
        print(DETECTIONS_HEADER, file=out, flush=True)
        seen = 0
        pairs = DetectionPairs()
        mounts: dict[tuple[str, str], str] = {}  # (worker_id, sensor_id) -> the mount as last printed
        deadline = time.monotonic() + duration_s if duration_s > 0 else float("inf")
        while not stop.is_set() and time.monotonic() < deadline and not (count and seen >= count):
            item = listener.get(0.2)
            if item is None:
                continue
            kind, msg = item
            if kind in ("detections", "latency"):
                pair = pairs.add(kind, msg)
                if pair is None:
                    continue
                print(format_detections(*pair), file=out, flush=True)
                seen += 1
            elif kind == "health" and show_health:
                print(format_health(msg), file=out, flush=True)
                for sensor in msg.sensors:
                    if sensor.mount is None:
                        continue
                    ident, mount = (msg.worker_id, sensor.sensor_id), sensor.mount
                    shown = format_mount(*ident, mount, reason=False)
                    if mounts.get(ident) != shown:
                        mounts[ident] = shown
                        print(format_mount(*ident, mount), file=out, flush=True)
            elif kind == "errors":
                print(
                    f"[error] {msg.key} {msg.code} {msg.field}: {msg.reason} (limit: {msg.limit})",
                    file=out,
                    flush=True,
                )
            elif kind == "invalid":
                print(f"[invalid] {msg}", file=out, flush=True)
        listener.close()
    return 0


# ------------------------------------------------------------------------------------------------- health


def query_health(
    session: zenoh.Session, worker_id: str | None, timeout_s: float, health_key: str = "fsd/health"
) -> list[HealthV1]:
    """HealthV1 of every worker answering ``<health_key>/<worker_id or *>``, retried until timeout_s."""
    selector = f"{health_key}/{worker_id or '*'}"
    deadline = time.monotonic() + timeout_s
    while True:
        replies = []
        left = max(0.05, min(1.0, deadline - time.monotonic()))
        for reply in session.get(selector, timeout=left, consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is not None:
                try:
                    replies.append(HealthV1.model_validate_json(reply.ok.payload.to_bytes()))
                except ValueError:
                    continue
        if replies or time.monotonic() >= deadline:
            return replies
        time.sleep(0.1)


def run_health(
    settings: ClientSettings, worker_id: str | None, timeout_s: float, as_json: bool, out: TextIO = sys.stdout
) -> int:
    """``fsd-service health``: exit 0 only when a (the) worker answers and is ready."""
    with open_session(settings) as session:
        replies = query_health(session, worker_id, timeout_s)
    for msg in replies:
        print(msg.model_dump_json(indent=2) if as_json else format_health(msg), file=out)
    if not replies:
        print(f"fsd-service health: no worker answered within {timeout_s:g} s", file=sys.stderr)
        return 1
    return 0 if any(m.state == "ready" for m in replies) else 1
