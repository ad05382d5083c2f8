"""Fixtures of the simulator tests (configs and oracles live in sim_helpers)."""

from __future__ import annotations

import pytest
from sim_helpers import SMALL

from fsd.sim import simulate


@pytest.fixture(scope="session")
def clean_result():
    """A noiseless small frame with its scene."""
    return simulate(7, SMALL.noiseless())


@pytest.fixture(scope="session")
def noisy_result():
    """A small frame with the default noise model."""
    return simulate(11, SMALL)
