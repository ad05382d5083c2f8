"""Fixtures of the service tests: a small real FSD checkpoint, worker processes, loopback zenoh sessions.

Every session is on 127.0.0.1 with an explicit free port and multicast scouting off; every wait is bounded."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from service_helpers import CLOUD_POINTS, ROOT, WorkerProcess, clean_env, free_port, small_cfg, start_worker  # noqa: F401


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory) -> Path:
    """A seeded checkpoint of the capped 'cpu' config, loaded by workers through fsd.load_detector(path)."""
    import torch

    from fsd.config import PRESETS
    from fsd.detector import save_checkpoint
    from fsd.model.fsd import FSD

    torch.manual_seed(0)
    model = FSD(replace(PRESETS["cpu"], **small_cfg()))
    path = tmp_path_factory.mktemp("ckpt") / "small.pt"
    save_checkpoint(path, model, "cpu")
    return path


@pytest.fixture(scope="session")
def clouds() -> list[np.ndarray]:
    """Eight simulated clouds [5000, 4] float32 (canonical frame)."""
    from service.tools import sim_frames

    return [f.points for f in sim_frames(0, 8, CLOUD_POINTS)]


@pytest.fixture
def session_to():
    """Factory: a zenoh peer session connected to an endpoint (closed at teardown)."""
    from service.settings import load_client_settings
    from service.transport import open_session

    opened = []

    def make(endpoint: str):
        session = open_session(load_client_settings(connect=[endpoint], listen=[]))
        opened.append(session)
        return session

    yield make
    for session in opened:
        session.close()


@pytest.fixture(scope="session")
def worker_starter():
    """start_worker as a fixture, for test modules that should not import this conftest by name."""
    return start_worker
