"""Start-up guards and operator warnings (issue 13, defect 5 and the unconfigured-sensor note).

Static and dynamic workers on the same input key are refused at start-up (they would both process its
sensors); a sensor without per-sensor settings is flagged in health and logged once; --max-bytes reaches
the codec limits. Workers run in-process with a stand-in model on real loopback zenoh sessions.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
from service_helpers import free_port
from test_accounting import _errors, _good, _send, _stats

from service import cli
from service.codec import encode_cloud
from service.predictor import Predictor
from service.settings import StartupError, load_worker_settings
from service.worker import Worker


class _Detector:
    name, version, preset, device = "stub", "0", "test", "cpu"
    class_names = ("car",)

    def predict(self, clouds: list) -> list:
        raise AssertionError("no cloud is sent in these tests")


class _Predictor(Predictor):
    def warm_up(self, num_points: int, seed: int = 0) -> float:
        return 0.0


def _worker(worker_id: str, port: int, connect: int | None = None, **over) -> Worker:
    settings = load_worker_settings(
        worker_id=worker_id,
        listen=[f"tcp/127.0.0.1:{port}"],
        connect=[] if connect is None else [f"tcp/127.0.0.1:{connect}"],
        **over,
    )
    return Worker(settings, _Predictor(_Detector()), log=io.StringIO())


@pytest.mark.parametrize("first, second", [("dynamic", "static"), ("static", "dynamic")])
def test_static_and_dynamic_workers_on_one_input_key_are_refused(first: str, second: str) -> None:
    p1, p2, p3 = free_port(), free_port(), free_port()
    a = _worker("a", p1, sharding=first)
    a.start(ready_timeout_s=30)
    try:
        b = _worker("b", p2, connect=p1, sharding=second)
        with pytest.raises(StartupError, match=f"{first} worker.*'a'.*disjoint"):
            b.start(ready_timeout_s=30)
        assert b._session is None  # the refused worker closed its session
        c = _worker("c", p3, connect=p1, sharding=second, input_key="fixed/*/points")
        c.start(ready_timeout_s=30)  # a disjoint key is fine
        assert c.stop(5.0)
        d = _worker("d", free_port(), connect=p1, sharding=first)
        d.start(ready_timeout_s=30)  # the same kind is fine
        assert d.stop(5.0)
    finally:
        a.stop(5.0)


@pytest.mark.parametrize("calibrate", [False, True])
def test_unconfigured_sensor_is_flagged_in_health_and_logged_once(calibrate: bool) -> None:
    """Off: flagged and warned once. On: a cloud with no ground is estimated, flagged, logged once per status."""
    sensors = [{"sensor_id": "kitti", "z_offset": 1.73}]
    settings = load_worker_settings(worker_id="u", sharding="static", sensors=sensors, calibrate=calibrate)
    w = Worker(settings, log=io.StringIO())
    for sid in ("kitti", "raw", "raw"):
        _send(w, sid, _good(sid))
    assert _errors(w) == []
    for sid, item in w.inbox.take(8):
        for _ in range(3):  # every cloud is fitted while the estimate is not ok: the status does not change
            w.loop.transform_for(sid, item)
    kitti, raw = _stats(w, "kitti"), _stats(w, "raw")
    assert (kitti.unconfigured, raw.unconfigured) == (False, True)
    assert (kitti.mount.source, kitti.mount.status, kitti.mount.applied) == ("settings", "ok", True)
    assert kitti.mount.height_m == 1.73 and kitti.mount.intensity_scale == 1.0
    assert raw.mount.source == ("estimated" if calibrate else "off") and not raw.mount.applied
    log = w.log.stream.getvalue()
    assert "kitti" not in log
    if calibrate:
        assert (raw.mount.status, raw.mount.num_clouds) == ("no_ground", 3), raw.mount
        assert log.count("sensor 'raw'") == 1 and "warning: sensor 'raw'" in log and "no ground" in log
    else:
        assert raw.mount.status == "off"
        assert log.count("warning: sensor 'raw'") == 1 and "--no-calibrate" in log


def test_a_failing_mount_estimate_keeps_serving(monkeypatch: pytest.MonkeyPatch) -> None:
    from fsd.data.calibrate import MountCalibrator

    def broken(self, points):
        raise RuntimeError("boom")

    monkeypatch.setattr(MountCalibrator, "update", broken)
    w = Worker(load_worker_settings(worker_id="f", sharding="static"), log=io.StringIO())
    _send(w, "raw", _good("raw"))
    ((sid, item),) = w.inbox.take(8)
    for _ in range(2):
        assert w.loop.transform_for(sid, item).is_identity
    raw = _stats(w, "raw")
    assert raw.unconfigured and (raw.mount.source, raw.mount.status, raw.mount.applied) == (
        "estimated",
        "pending",
        False,
    )
    log = w.log.stream.getvalue()
    assert log.count("mount estimate of sensor 'raw' failed (RuntimeError: boom)") == 1, log


def test_max_bytes_flag_reaches_the_codec_limits(monkeypatch: pytest.MonkeyPatch) -> None:
    import service.worker

    seen = []

    def fake_run_worker(settings) -> int:
        seen.append(settings)
        return 0

    monkeypatch.setattr(service.worker, "run_worker", fake_run_worker)
    assert cli.main(["run", "--max-bytes", "4096", "--listen", "tcp/127.0.0.1:0"]) == 0
    (settings,) = seen
    assert settings.max_bytes == 4096 and settings.codec_limits().max_bytes == 4096
    w = Worker(settings, log=io.StringIO())
    _send(w, "front", _good("front"))  # 4 points: under the limit
    _send(w, "front", encode_cloud(np.zeros((300, 4), np.float32), "front", "f", 1, 1))  # 4.8 kB: over
    (err,) = _errors(w)
    assert (err.code, err.limit) == ("limit", "bytes <= 4096")
    assert _stats(w, "front").queue_depth == 1


def test_health_this_host_answers_only_for_this_hosts_default_ids() -> None:
    """The container HEALTHCHECK form: a ready worker of another host does not make this one healthy."""
    p1, p2 = free_port(), free_port()
    other = _worker("elsewhere-1", p1)
    mine = Worker(
        load_worker_settings(listen=[f"tcp/127.0.0.1:{p2}"]), _Predictor(_Detector()), log=io.StringIO()
    )
    other.start(ready_timeout_s=30)
    try:
        args = ["health", "--connect", f"tcp/127.0.0.1:{p1}", "--connect", f"tcp/127.0.0.1:{p2}"]
        args += ["--timeout", "1"]
        assert cli.main(args) == 0  # any ready worker
        assert cli.main([*args, "--this-host"]) == 1  # a ready worker, but not one of this host
        mine.start(ready_timeout_s=30)  # default id <hostname>-<pid>
        try:
            assert cli.main([*args, "--this-host"]) == 0
        finally:
            mine.stop(5.0)
    finally:
        other.stop(5.0)
