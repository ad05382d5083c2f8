"""Every message ends in exactly one of processed / dropped / rejected / not_owned (issue 13, defects 2, 3).

The worker's subscriber callback is driven in-process with stand-in samples (no model, no session): a
boolean seq, a payload speaking for another sensor, a sensor id with '/', and an ErrorV1 that cannot be
built all end as ``rejected`` with an ErrorV1 queued for publication.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import msgpack
import numpy as np
import pytest

from schemas import ErrorV1
from service import codec
from service.codec import encode_cloud
from service.settings import load_worker_settings
from service.worker import Worker


@dataclass
class _Payload:
    data: bytes

    def to_bytes(self) -> bytes:
        return self.data


@dataclass
class _Sample:
    key_expr: str
    payload: _Payload


def _worker() -> tuple[Worker, io.StringIO]:
    log = io.StringIO()
    return Worker(load_worker_settings(worker_id="acct", sharding="static"), log=log), log


def _send(w: Worker, sensor: str, payload: bytes) -> None:
    w.intake.on_cloud(_Sample(f"lidar/{sensor}/points", _Payload(payload)))


def _errors(w: Worker) -> list[ErrorV1]:
    out = []
    while not w.outbox.queue.empty():
        kind, item = w.outbox.queue.get_nowait()
        if kind == "error":
            out.append(item)
    return out


def _stats(w: Worker, sensor: str):
    (s,) = [s for s in w.monitor.health().sensors if s.sensor_id == sensor]
    return s


def _good(sensor: str, seq: int = 0) -> bytes:
    return encode_cloud(np.ones((4, 4), np.float32), sensor, "f", 1, seq)


def _header(sensor: str, **over) -> bytes:
    raw = msgpack.unpackb(_good(sensor))
    raw.update(over)
    return msgpack.packb(raw, use_bin_type=True)


def test_boolean_seq_is_rejected_with_an_error() -> None:
    w, _ = _worker()
    _send(w, "b", _header("b", seq=True))
    (err,) = _errors(w)
    assert (err.code, err.field, err.seq, err.sensor_id) == ("schema", "seq", None, "b")
    s = _stats(w, "b")
    assert (s.received, s.rejected, s.processed, s.dropped, s.queue_depth) == (1, 1, 0, 0, 0)


def test_payload_speaking_for_another_sensor_is_rejected() -> None:
    w, _ = _worker()
    _send(w, "fuzz", _good("good"))
    _send(w, "good", _good("good"))
    (err,) = _errors(w)
    assert (err.code, err.field, err.key, err.sensor_id) == (
        "sensor",
        "sensor_id",
        "lidar/fuzz/points",
        "fuzz",
    )
    assert _stats(w, "fuzz").rejected == 1 and _stats(w, "good").queue_depth == 1
    assert [sid for sid, _ in w.inbox.take(8)] == ["good"]  # only the honest cloud reaches the model


def test_sensor_id_with_a_slash_is_rejected() -> None:
    w, _ = _worker()
    _send(w, "a", _header("a", sensor_id="a/b"))
    (err,) = _errors(w)
    assert (err.code, err.field) == ("schema", "sensor_id")
    assert _stats(w, "a").rejected == 1


def test_failing_error_builder_still_counts_and_reports(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(self, *args, **kwargs):
        raise ValueError("cannot build this error")

    monkeypatch.setattr(codec.CloudRejected, "to_error", broken)
    w, log = _worker()
    for _ in range(3):
        _send(w, "x", b"\x93not msgpack")
    errors = _errors(w)
    assert len(errors) == 3 and all(e.code == "decode" and "cannot build" in e.reason for e in errors)
    assert _stats(w, "x").rejected == 3 and _stats(w, "x").received == 3
    assert log.getvalue().count("last resort") == 1  # logged once, not once per message


def test_when_even_the_minimal_error_fails_the_message_is_still_counted(monkeypatch) -> None:
    import service.intake as intake_module

    def broken(self, *args, **kwargs):
        raise ValueError("cannot build this error")

    monkeypatch.setattr(codec.CloudRejected, "to_error", broken)
    w, _ = _worker()
    monkeypatch.setattr(intake_module, "ErrorV1", None)  # calling it raises TypeError
    _send(w, "y", b"\x93not msgpack")
    assert _errors(w) == []
    s = _stats(w, "y")
    assert (s.received, s.rejected) == (1, 1) and w.monitor.errors_not_published == 1
