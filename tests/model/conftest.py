"""Fixtures of the model tests."""

from __future__ import annotations

import pytest
from fsd_helpers import make_small_frames

from fsd.structures import Frame


@pytest.fixture(scope="session")
def small_frames() -> list[Frame]:
    return make_small_frames()
