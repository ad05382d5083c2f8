"""Shared fixtures of the reader tests: the real-data folder and a slow points-in-box oracle."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fsd.data.real_data import real_data_root

#: $FSD_REAL_DATA (tests/conftest.py defaults it to the fixtures beside the clone).
REAL_DIR = real_data_root().resolve()


def count_points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Oracle: per box, points with |dx'| <= l/2, |dy'| <= w/2, |dz| <= h/2 after rotating by -yaw. [M] int64."""
    out = []
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    for x, y, z, length, w, h, yaw in np.asarray(boxes, dtype=np.float64):
        d = xyz - (x, y, z)
        c, s = np.cos(-yaw), np.sin(-yaw)
        dx = d[:, 0] * c - d[:, 1] * s
        dy = d[:, 0] * s + d[:, 1] * c
        out.append(
            int(np.sum((np.abs(dx) <= length / 2) & (np.abs(dy) <= w / 2) & (np.abs(d[:, 2]) <= h / 2)))
        )
    return np.array(out, dtype=np.int64)


def near_ground_z(points: np.ndarray) -> float:
    """Oracle ground height: median z of 5-15 m points within 0.5 m of that ring's 1st z-percentile."""
    r = np.hypot(points[:, 0], points[:, 1])
    z = points[(r > 5) & (r < 15), 2].astype(np.float64)
    return float(np.median(z[z < np.percentile(z, 1) + 0.5]))


@pytest.fixture(scope="session")
def real_dir() -> Path:
    if not REAL_DIR.is_dir():
        pytest.skip(f"real LiDAR fixtures not found at {REAL_DIR}")
    return REAL_DIR


@pytest.fixture(scope="session")
def points_in_boxes():
    return count_points_in_boxes


@pytest.fixture(scope="session")
def ground_z():
    return near_ground_z
