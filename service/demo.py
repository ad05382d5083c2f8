"""``fsd-service demo``: a worker process, a simulated publisher and a live table, then a summary.

Everything runs on embedded defaults on loopback: the worker is a child process (``python -m service.cli
run``) listening on a free 127.0.0.1 port with multicast scouting off. This process simulates LiDAR sweeps,
sends two per sensor to measure the model's time on this machine, then publishes at a rate the machine can
keep up with (unless --rate is given), prints one row per detections message under a header, stops the
worker with SIGTERM once every sweep is accounted for, and prints a summary that says what the numbers mean.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import zenoh

from service.settings import ClientSettings, StartupError, load_client_settings
from service.tools import (
    DETECTIONS_HEADER,
    DetectionPairs,
    OutputListener,
    format_detections,
    publish_clouds,
    query_health,
    sim_frames,
)
from service.transport import open_session

#: Distinct simulated sweeps per sensor; the publisher replays them in a loop.
SIM_SWEEPS = 8
#: How long the sized demo publishes (seconds), and the share of the worker's time it may fill.
DEMO_SECONDS = 20.0
DEMO_LOAD = 0.8


def plan_rate(infer_ms: float, num_sensors: int, max_rate_hz: float = 10.0) -> float:
    """A publish rate per sensor (Hz) that keeps the worker about DEMO_LOAD busy: half-Hz steps, 0.1 Hz least."""
    rate = DEMO_LOAD * 1000.0 / (max(infer_ms, 1.0) * max(num_sensors, 1))
    if rate >= 1.0:
        rate = math.floor(rate * 2.0) / 2.0
    else:
        rate = max(0.1, math.floor(rate * 10.0) / 10.0)
    return float(min(max_rate_hz, rate))


def plan_frames(rate_hz: float, seconds: float = DEMO_SECONDS) -> int:
    """Sweeps per sensor that fill about ``seconds`` at ``rate_hz``: at least 5, at most 300."""
    return int(min(300, max(5, round(rate_hz * seconds))))


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class DemoSummary:
    """What the demo saw: sweeps in and out, drops, detections per class, latency (ms)."""

    frames_in: int = 0
    frames_out: int = 0
    dropped: int = 0
    rejected: int = 0
    per_class: Counter = field(default_factory=Counter)
    age_ms: list[float] = field(default_factory=list)
    infer_ms: list[float] = field(default_factory=list)
    service_ms: list[float] = field(default_factory=list)
    worker_exit: int | None = None
    model: str = ""
    rate_hz: float = 0.0
    rate_why: str = ""

    def lines(self) -> list[str]:
        def pct(values: list[float], q: float) -> str:
            return f"{np.percentile(values, q):.1f}" if values else "-"

        classes = ", ".join(f"{k} {v}" for k, v in sorted(self.per_class.items())) or "none"
        lines = [
            "== fsd-service demo summary ==",
            f"model            {self.model}",
            f"published        {self.rate_hz:g} Hz per sensor ({self.rate_why})",
            f"frames in        {self.frames_in}",
            f"frames out       {self.frames_out}",
            f"dropped          {self.dropped} (latest-wins), rejected {self.rejected}",
            f"detections       {sum(self.per_class.values())} ({classes}; boxes scored >= the model's default)",
            f"age ms           p50 {pct(self.age_ms, 50)}  p99 {pct(self.age_ms, 99)}  (stamp -> published)",
            f"inference ms     p50 {pct(self.infer_ms, 50)}  p99 {pct(self.infer_ms, 99)}",
            f"service ms       p50 {pct(self.service_ms, 50)}  p99 {pct(self.service_ms, 99)}  (received -> published)",
            f"worker exit code {self.worker_exit}",
        ]
        if self.dropped:
            lines.append(
                f"note: {self.dropped} sweeps were dropped on purpose. When sweeps arrive faster than the model "
                "runs, the worker keeps only each sensor's newest one (latest-wins), so detections stay fresh "
                "instead of queueing. To drop fewer: publish slower (--rate), use smaller clouds "
                "(--max-points), or run on a GPU (--device cuda)."
            )
        if self.infer_ms:
            p50 = float(np.percentile(self.infer_ms, 50))
            verdict = "keeps up with" if p50 <= 100.0 else "cannot keep up with"
            lines.append(f"note: at {p50:.0f} ms per sweep this machine {verdict} one 10 Hz LiDAR.")
        return lines


def run_demo(
    frames: int | None = None,
    num_sensors: int = 1,
    rate_hz: float | None = None,
    checkpoint: str = "cpu",
    device: str = "cpu",
    max_points: int | None = None,
    port: int | None = None,
    quiet: bool = False,
    ready_timeout_s: float = 300.0,
    extra_worker_args: tuple[str, ...] = (),
    view_port: int | None = None,
) -> int:
    """Run the demo; prints the summary and returns 0 when detections came back and the worker exited 0.

    frames / rate_hz: sweeps per sensor and publish rate; None sizes them to this machine (one sweep per
    sensor is timed first, then plan_rate and plan_frames). view_port: also serve the Foxglove live view
    (service/view.py) on this port while the demo runs.
    """
    port = port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    worker_id = f"demo-{os.getpid()}"
    cmd = [sys.executable, "-m", "service.cli", "run", "--listen", endpoint, "--worker-id", worker_id]
    cmd += ["--checkpoint", checkpoint, "--device", device, *extra_worker_args]
    sensors = [f"sim{i}" for i in range(num_sensors)] if num_sensors > 1 else ["front"]
    log = sys.stderr
    keys = ", ".join(f"lidar/{sid}/points" for sid in sensors)
    print(
        f"fsd-service demo: a detection worker (a child process) listens on {endpoint}; this process simulates "
        f"{SIM_SWEEPS} LiDAR sweeps per sensor (replayed in a loop), publishes them to {keys}, and prints what "
        "the worker publishes on fsd/detections and fsd/latency.",
        file=log,
        flush=True,
    )
    clouds = {sid: sim_frames(1000 * i, SIM_SWEEPS, max_points) for i, sid in enumerate(sensors)}
    env = dict(os.environ)
    for name in ("FSD_MODE", "FSD_CONNECT", "FSD_ZENOH_CONFIG", "ZENOH_CONFIG"):
        env.pop(name, None)
    worker = subprocess.Popen(cmd, env=env, stderr=None if not quiet else subprocess.DEVNULL)
    summary = DemoSummary()
    try:
        settings = load_client_settings(mode="peer", connect=[endpoint], listen=[], zenoh_config=None)
        with (
            _open_when_listening(settings, worker, port, ready_timeout_s) as session,
            contextlib.ExitStack() as view_stack,
        ):
            if view_port is not None:
                from service.view import LiveView

                view = view_stack.enter_context(LiveView(session, port=view_port))
                print(
                    f"fsd-service demo: Foxglove live view on ws://127.0.0.1:{view.port}",
                    file=log,
                    flush=True,
                )
            listener = OutputListener(session)
            deadline = time.monotonic() + ready_timeout_s
            while True:
                replies = query_health(session, worker_id, 1.0)
                ready = next((r for r in replies if r.state == "ready"), None)
                if ready is not None:
                    info = ready.model
                    summary.model = "?" if info is None else f"{info.name} {info.version} ({info.preset})"
                    break
                if worker.poll() is not None or time.monotonic() > deadline:
                    raise StartupError(f"the worker did not become ready (exit code {worker.poll()})")
            if rate_hz is None:
                infer_ms = _time_sweeps(session, listener, clouds, worker, ready_timeout_s)
                rate_hz = plan_rate(infer_ms, len(sensors))
                summary.rate_why = (
                    f"sized to this machine: a timed sweep took {infer_ms:.0f} ms, so {rate_hz:g} Hz keeps the worker "
                    f"about {100 * DEMO_LOAD:.0f}% busy; --rate sets it"
                )
            else:
                summary.rate_why = "--rate"
            summary.rate_hz = rate_hz
            if frames is None:
                frames = plan_frames(rate_hz)
            print(
                f"fsd-service demo: worker ready; publishing {frames} sweeps per sensor at {rate_hz:g} Hz "
                f"({summary.rate_why}). One row per detections message:",
                file=log,
                flush=True,
            )
            if not quiet:
                print(DETECTIONS_HEADER, file=log)
                print(
                    "(age_ms: sweep stamp -> boxes published; infer_ms: model time of the batch; batch: clouds "
                    "inferred together; classes: boxes per class)",
                    file=log,
                    flush=True,
                )
            stop = threading.Event()
            report: dict[str, dict[str, int]] = {}
            pub = threading.Thread(
                target=lambda: report.update(
                    sent=publish_clouds(
                        session, clouds, rate_hz, frames, wait_subscriber_s=10.0, stop=stop, log=None
                    ).sent
                ),
                daemon=True,
            )
            pub.start()
            pairs = DetectionPairs()
            last_health = None
            idle_deadline = None
            while True:
                item = listener.get(0.2)
                if item is not None:
                    kind, msg = item
                    if kind in ("detections", "latency"):
                        if kind == "detections":
                            summary.frames_out += 1
                            summary.per_class.update(b.label for b in msg.boxes)
                        else:
                            summary.age_ms.append(msg.age_ms)
                            summary.infer_ms.append(msg.infer_ms)
                            summary.service_ms.append(msg.service_ms)
                        pair = pairs.add(kind, msg)
                        if pair is not None and not quiet:
                            print(format_detections(*pair), file=log, flush=True)
                    elif kind == "health" and msg.worker_id == worker_id:
                        last_health = msg
                if pub.is_alive():
                    continue
                sent = sum(report.get("sent", {}).values())
                if last_health is not None and _settled(last_health, sent):
                    break
                idle_deadline = idle_deadline or time.monotonic() + 120.0
                if time.monotonic() > idle_deadline or worker.poll() is not None:
                    break
            summary.frames_in = sum(report.get("sent", {}).values())
            worker.send_signal(signal.SIGTERM)
            summary.worker_exit = worker.wait(60)
            while (item := listener.get(0.5)) is not None:  # the final 'stopped' health
                if item[0] == "health" and item[1].worker_id == worker_id:
                    last_health = item[1]
            listener.close()
        if last_health is not None:
            summary.dropped = sum(s.dropped for s in last_health.sensors)
            summary.rejected = sum(s.rejected for s in last_health.sensors)
    finally:
        if worker.poll() is None:
            worker.kill()
            worker.wait(10)
    for line in summary.lines():
        print(line)
    ok = summary.frames_out > 0 and summary.worker_exit == 0
    return 0 if ok else 1


def _time_sweeps(
    session, listener: OutputListener, clouds, worker, timeout_s: float, rounds: int = 2
) -> float:
    """Publish one sweep per sensor, ``rounds`` times in turn, and return the slowest model time (ms) the
    worker reports in the last round (the first call of a fresh process is slower than the rest)."""
    infer_ms = 0.0
    for _ in range(rounds):
        publish_clouds(session, clouds, 0.0, 1, wait_subscriber_s=10.0, log=None)
        want, got = set(clouds), dict[str, float]()
        deadline = time.monotonic() + timeout_s
        while set(got) != want:
            item = listener.get(0.2)
            if item is not None and item[0] == "latency" and item[1].sensor_id in want:
                got[item[1].sensor_id] = item[1].infer_ms
            if worker.poll() is not None or time.monotonic() > deadline:
                raise StartupError(f"the worker did not answer the timing sweep (exit code {worker.poll()})")
        infer_ms = max(got.values())
    while listener.get(0.3) is not None:  # the timing sweeps' detections and health: not part of the run
        pass
    return infer_ms


def _settled(health, sent: int) -> bool:
    """Every published sweep has been processed, dropped or rejected."""
    recv = sum(s.received for s in health.sensors)
    done = sum(s.processed + s.dropped + s.rejected for s in health.sensors)
    return recv >= sent and done == recv


class _open_when_listening:
    """Context manager: wait until the worker's port accepts TCP, then open the client session."""

    def __init__(self, settings: ClientSettings, worker: subprocess.Popen, port: int, timeout_s: float):
        self.settings, self.worker, self.port, self.timeout_s = settings, worker, port, timeout_s
        self.session: zenoh.Session | None = None

    def __enter__(self) -> zenoh.Session:
        deadline = time.monotonic() + self.timeout_s
        while True:
            if self.worker.poll() is not None:
                raise StartupError(f"the worker exited with code {self.worker.returncode} before listening")
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2):
                    break
            except OSError:
                if time.monotonic() > deadline:
                    raise StartupError(f"the worker did not listen on port {self.port}") from None
                time.sleep(0.1)
        self.session = open_session(self.settings)
        return self.session

    def __exit__(self, *exc) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None
