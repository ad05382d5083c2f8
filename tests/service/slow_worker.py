"""A worker process whose model is stuck in native torch code: ``python slow_worker.py ENDPOINT ID DRAIN_S``.

Used by the shutdown tests (issue 13, defect 4): a thread inside torch when the interpreter tears down made
the process abort (``terminate called without an active exception``, exit -6); a ``time.sleep`` stand-in
does not reproduce that. The model loops on small matmuls for at most 120 s per batch.
"""

from __future__ import annotations

import sys
import time

import torch

from service.predictor import Predictor
from service.settings import load_worker_settings
from service.worker import run_worker


class StuckDetector:
    """Stand-in for fsd's detector: the attributes the worker reads, and a predict that stays in torch."""

    name, version, preset, device = "stuck", "0", "test", "cpu"
    class_names = ("car",)

    def predict(self, clouds: list) -> list:
        a = torch.randn(256, 256)  # [256, 256]
        t0 = time.monotonic()
        while time.monotonic() - t0 < 120:
            a = torch.tanh(a @ a)  # [256, 256]
        raise RuntimeError("stuck model gave up")


class StuckPredictor(Predictor):
    def warm_up(self, num_points: int, seed: int = 0) -> float:
        return 0.0


def main(endpoint: str, worker_id: str, drain_s: str) -> int:
    settings = load_worker_settings(
        listen=[endpoint], worker_id=worker_id, drain_timeout_s=float(drain_s), max_wait_ms=0.0
    )
    return run_worker(settings, predictor=StuckPredictor(StuckDetector()))


if __name__ == "__main__":
    torch.set_num_threads(1)
    raise SystemExit(main(*sys.argv[1:4]))
