"""Clouds in the canonical frame need no mount estimate (issue 26, point 5).

`fsd-service publish` sends simulated clouds (and files, with `--frame canonical`, the default) with
frame_id 'canonical': ground at z = 0 already. Estimating a mount on them found the ground "above the sensor"
and logged a false warning. Such clouds now get the identity, applied, with nothing estimated or logged;
the same clouds under a sensor frame id still feed the estimate (and get its warning). The clouds are the
publisher's own (service.tools.sim_frames); the worker runs in-process with its real mount code.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
from test_accounting import _errors, _send, _stats

from schemas import CANONICAL_FRAME_ID
from service.codec import encode_cloud
from service.settings import load_worker_settings
from service.tools import sim_frames
from service.worker import Worker


@pytest.fixture(scope="module")
def clouds() -> list:
    frames = sim_frames(0, 3, max_points=20_000)  # what `fsd-service publish` (--source sim) sends
    assert {f.frame_id for f in frames} == {CANONICAL_FRAME_ID}
    return frames


def _feed(w: Worker, sensor: str, clouds, frame_id: str | None = None) -> list:
    """Send each cloud (as the publisher encodes it) and compute its transform as a batch would."""
    out = []
    for seq, fr in enumerate(clouds):
        _send(w, sensor, encode_cloud(fr.points, sensor, frame_id or fr.frame_id, 1, seq))
        for sid, item in w.inbox.take(8):
            out.append(w.loop.transform_for(sid, item))
    assert _errors(w) == []
    return out


def test_canonical_clouds_get_the_identity_without_an_estimate_or_a_warning(clouds) -> None:
    w = Worker(load_worker_settings(worker_id="c", sharding="static"), log=io.StringIO())
    transforms = _feed(w, "sim", clouds)
    assert len(transforms) == len(clouds) and all(t.is_identity for t in transforms)
    assert w.loop.mounts.get("sim", "lidar/sim/points").calibrator is None  # nothing was estimated
    s = _stats(w, "sim")
    assert not s.unconfigured, s  # the identity is the right transform: no "boxes may be wrong" flag
    m = s.mount
    assert (m.source, m.status, m.applied, m.num_clouds) == ("off", "off", True, 0), m
    assert (m.height_m, m.roll_deg, m.pitch_deg, m.intensity_scale) == (0.0, 0.0, 0.0, 1.0), m
    assert "canonical" in m.reason
    assert (
        w.log.stream.getvalue() == ""
    )  # no "estimated mount above_sensor: ... using the identity transform"


def test_the_same_clouds_in_a_sensor_frame_are_still_estimated(clouds) -> None:
    """What the canonical rule skips: the estimate on a canonical cloud says above_sensor and warns."""
    w = Worker(load_worker_settings(worker_id="r", sharding="static"), log=io.StringIO())
    _feed(w, "raw", clouds, frame_id="velodyne")
    m = _stats(w, "raw").mount
    assert (m.source, m.status, m.applied, m.num_clouds) == ("estimated", "above_sensor", False, 3), m
    log = w.log.stream.getvalue()
    assert "warning: sensor 'raw'" in log and "above_sensor" in log and "identity" in log, log


def test_a_raw_sensor_frame_cloud_is_estimated_and_applied_and_a_switch_starts_afresh(clouds) -> None:
    """A sensor 1.73 m up (the canonical clouds lowered) gets an ok estimate; the same sensor then sending
    canonical clouds gets the identity, and back again a fresh estimate."""
    w = Worker(load_worker_settings(worker_id="s", sharding="static"), log=io.StringIO())
    lowered = [type(fr)(fr.points - np.array([0, 0, 1.73, 0], np.float32), "velodyne") for fr in clouds]
    transforms = _feed(w, "top", lowered)
    m = _stats(w, "top").mount
    assert (m.source, m.status, m.applied) == ("estimated", "ok", True), m
    assert m.height_m == pytest.approx(1.73, abs=0.05) and transforms[-1].canonical_from_sensor[2, 3] > 1.6
    assert all(t.is_identity for t in _feed(w, "top", clouds[:1]))  # canonical now: no estimate
    assert (_stats(w, "top").mount.source, _stats(w, "top").mount.applied) == ("off", True)
    _feed(w, "top", lowered[:1])
    m = _stats(w, "top").mount
    assert (m.source, m.num_clouds) == ("estimated", 1), m  # a new estimate, not the old window


def test_a_settings_entry_still_wins_over_a_canonical_frame_id(clouds) -> None:
    settings = load_worker_settings(
        worker_id="e", sharding="static", sensors=[{"sensor_id": "k", "z_offset": 1.5}]
    )
    w = Worker(settings, log=io.StringIO())
    (first, *_) = _feed(w, "k", clouds[:1])
    assert first.canonical_from_sensor[2, 3] == 1.5 and _stats(w, "k").mount.source == "settings"
