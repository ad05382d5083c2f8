"""Helpers of the service tests (importable by name: tests/service has no package): paths, free ports, the
small model config, worker processes. Fixtures live in conftest.py."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

from fsd.data.real_data import real_data_root

ROOT = Path(__file__).resolve().parents[2]
#: The real LiDAR fixtures, $FSD_REAL_DATA (tests/conftest.py defaults it; tests that use them skip when absent).
REAL_DIR = real_data_root().resolve()
KITTI_SCAN = REAL_DIR / "kitti" / "training" / "velodyne" / "000000.bin"


CLOUD_POINTS = 5000


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def small_cfg():
    """The shipped 'cpu' preset with tight foreground caps and zero score thresholds.

    At random initialisation this still yields boxes (so identity checks compare real detections) and
    stays fast on 2 cores.
    """
    from fsd.config import PRESETS

    cpu = PRESETS["cpu"]
    return dict(
        grouping=replace(cpu.grouping, score_thresh=(0.0,) * 5, max_fg_per_class=150, max_groups=12),
        correction=replace(cpu.correction, max_proposals=12),
        test=replace(cpu.test, score_thresh=0.0, max_det=12),
    )


def clean_env() -> dict[str, str]:
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith("FSD_") and k not in ("ZENOH_CONFIG", "ROS_DISTRO")
    }
    env["PYTHONPATH"] = str(ROOT)
    env["OMP_NUM_THREADS"] = "2"
    return env


@dataclass
class WorkerProcess:
    """A `python -m service.cli run` child process on 127.0.0.1:port."""

    proc: subprocess.Popen
    port: int
    worker_id: str
    log_path: Path

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def log(self) -> str:
        return self.log_path.read_text() if self.log_path.exists() else ""

    def terminate(self, timeout_s: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
            raise


def start_worker(checkpoint: Path, tmp_path: Path, *extra: str, worker_id: str = "w") -> WorkerProcess:
    """Start a worker and wait (bounded) until its health query says ready."""
    from service.settings import load_client_settings
    from service.tools import query_health
    from service.transport import open_session

    port = free_port()
    log_path = tmp_path / f"worker-{worker_id}-{port}.log"
    cmd = [sys.executable, "-m", "service.cli", "run", "--listen", f"tcp/127.0.0.1:{port}"]
    cmd += ["--worker-id", worker_id, "--checkpoint", str(checkpoint), "--warmup-points", "2000", *extra]
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=clean_env(), stdout=log, stderr=subprocess.STDOUT)
    worker = WorkerProcess(proc, port, worker_id, log_path)
    deadline = time.monotonic() + 120
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"worker exited with {proc.returncode}:\n{worker.log()}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                break
        except OSError:
            if time.monotonic() > deadline:
                proc.kill()
                raise RuntimeError(f"worker never listened:\n{worker.log()}") from None
            time.sleep(0.1)
    settings = load_client_settings(connect=[worker.endpoint], listen=[])
    with open_session(settings) as session:
        while not any(h.state == "ready" for h in query_health(session, worker_id, 1.0)):
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                raise RuntimeError(f"worker never became ready:\n{worker.log()}")
    return worker
