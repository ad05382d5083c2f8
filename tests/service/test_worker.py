"""The worker end to end over real zenoh on loopback, with the worker in its own process.

publisher -> worker -> subscriber; batch 1 vs 4 give the same boxes; a slow model keeps staleness at about
one frame and the counters add up exactly; malformed input yields ErrorV1 while valid frames are served;
the health query answers; SIGTERM drains and exits 0.
"""

from __future__ import annotations

import queue
import signal
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest
import zenoh
from service_helpers import ROOT, WorkerProcess, clean_env, free_port, start_worker

from schemas import DetectionsV1, ErrorV1, HealthV1, LatencyV1
from service.codec import encode_cloud
from service.tools import DETECTIONS_HEADER, query_health
from service.transport import MSGPACK


class Outputs:
    """Subscribes to a worker's four outputs, one queue per message type; callbacks only parse and enqueue."""

    MODELS = {
        "fsd/detections": DetectionsV1,
        "fsd/latency": LatencyV1,
        "fsd/errors": ErrorV1,
        "fsd/health": HealthV1,
    }

    def __init__(self, session: zenoh.Session):
        self.queues: dict[type, queue.Queue] = {m: queue.Queue() for m in self.MODELS.values()}
        self._subs = [
            session.declare_subscriber(
                key, lambda s, m=model: self.queues[m].put(m.model_validate_json(s.payload.to_bytes()))
            )
            for key, model in self.MODELS.items()
        ]

    def collect(self, kind: type, n: int, timeout_s: float = 60.0) -> list:
        """The next n messages of one kind, bounded by timeout_s."""
        out, deadline = [], time.monotonic() + timeout_s
        while len(out) < n and time.monotonic() < deadline:
            try:
                out.append(self.queues[kind].get(timeout=0.1))
            except queue.Empty:
                continue
        return out

    def drain(self, kind: type, seconds: float) -> list:
        """Everything of one kind that arrives within seconds."""
        out, deadline = [], time.monotonic() + seconds
        while time.monotonic() < deadline:
            try:
                out.append(self.queues[kind].get(timeout=0.05))
            except queue.Empty:
                pass
        return out


def cloud_publisher(session: zenoh.Session, sensor: str):
    pub = session.declare_publisher(
        f"lidar/{sensor}/points", encoding=MSGPACK, congestion_control=zenoh.CongestionControl.BLOCK
    )
    deadline = time.monotonic() + 10
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.02)
    assert pub.matching_status.matching, "the worker's subscriber never matched"
    return pub


def settle(
    session: zenoh.Session, worker_id: str, expected_received: int, timeout_s: float = 30.0
) -> HealthV1:
    """Poll the health query until every message is accounted for (bounded)."""
    deadline = time.monotonic() + timeout_s
    while True:
        (h,) = query_health(session, worker_id, 2.0)
        recv = sum(s.received for s in h.sensors)
        idle = all(s.queue_depth == 0 and s.in_flight == 0 for s in h.sensors)
        if (recv >= expected_received and idle) or time.monotonic() > deadline:
            return h
        time.sleep(0.1)


@pytest.fixture(scope="module")
def worker(checkpoint, tmp_path_factory):
    w = start_worker(checkpoint, tmp_path_factory.mktemp("w"), "--max-batch", "4", "--max-wait-ms", "400")
    yield w
    w.terminate()


def test_publisher_to_worker_to_subscriber(worker, session_to, clouds) -> None:
    session = session_to(worker.endpoint)
    out = Outputs(session)
    pub = cloud_publisher(session, "e2e")
    stamps = []
    for seq in range(3):
        stamps.append(time.time_ns())
        pub.put(encode_cloud(clouds[seq], "e2e", "velodyne", stamps[-1], seq))
        (det,) = out.collect(DetectionsV1, 1)
        assert (det.sensor_id, det.frame_id, det.stamp_ns, det.seq) == ("e2e", "velodyne", stamps[-1], seq)
        assert det.worker_id == worker.worker_id and det.timing.batch_size == 1
        assert det.model.device == "cpu" and det.class_names == (
            "car",
            "truck",
            "bus",
            "pedestrian",
            "cyclist",
        )
        assert len(det.boxes) > 0 and all(b.label == det.class_names[b.label_id] for b in det.boxes)
        assert [b.score for b in det.boxes] == sorted((b.score for b in det.boxes), reverse=True)
    lat = out.collect(LatencyV1, 3, timeout_s=5)
    assert {m.seq for m in lat if m.sensor_id == "e2e"} >= {1, 2}
    assert all(m.age_ms >= m.service_ms - 1 and m.infer_ms > 0 for m in lat)
    h = settle(session, worker.worker_id, 3)
    (s,) = [s for s in h.sensors if s.sensor_id == "e2e"]
    assert (s.received, s.processed, s.dropped, s.rejected, s.last_seq) == (3, 3, 0, 0, 2)
    assert s.unconfigured  # no --sensors entry: flagged (clouds taken as canonical)
    assert h.state == "ready" and h.model is not None
    assert h.diagnostic.last_processing_ms is not None and h.diagnostic.last_processing_ms > 0


def test_batch_of_four_matches_batch_of_one(worker, session_to, clouds) -> None:
    session = session_to(worker.endpoint)
    out = Outputs(session)
    sensors = [f"b{i}" for i in range(4)]
    pubs = [cloud_publisher(session, sid) for sid in sensors]
    for i, pub in enumerate(pubs):  # all four inside one max_wait window
        pub.put(encode_cloud(clouds[i], sensors[i], "f", 1, 0))
    batched = {d.sensor_id: d for d in out.collect(DetectionsV1, 4)}
    assert set(batched) == set(sensors), (
        batched.keys(),
        query_health(session, worker.worker_id, 2.0),
        worker.log(),
    )
    assert max(d.timing.batch_size for d in batched.values()) >= 2
    singles = {}
    for i, pub in enumerate(pubs):  # one at a time: batches of one
        pub.put(encode_cloud(clouds[i], sensors[i], "f", 1, 1))
        got = out.collect(DetectionsV1, 1)
        assert len(got) == 1, (query_health(session, worker.worker_id, 2.0), worker.log())
        assert got[0].timing.batch_size == 1
        singles[got[0].sensor_id] = got[0]
    for sid in sensors:
        a = np.array([[b.x, b.y, b.z, b.l, b.w, b.h, b.yaw, b.score, b.label_id] for b in batched[sid].boxes])
        b = np.array([[b.x, b.y, b.z, b.l, b.w, b.h, b.yaw, b.score, b.label_id] for b in singles[sid].boxes])
        assert a.shape == b.shape and len(a) > 0
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4)


def test_malformed_messages_each_produce_an_error_and_serving_goes_on(worker, session_to, clouds) -> None:
    session = session_to(worker.endpoint)
    out = Outputs(session)
    pub = cloud_publisher(session, "bad")
    good = encode_cloud(clouds[0], "bad", "f", 1, 0)
    nan = clouds[1].copy()
    nan[5, 0] = np.nan
    header = msgpack.unpackb(good)
    malformed = [
        (b"\x93not msgpack at all", "decode", None),
        (msgpack.packb({**header, "points": header["points"][:-4]}), "schema", "points"),
        (msgpack.packb({**header, "dtype": "float64"}), "dtype", "dtype"),
        (encode_cloud(nan, "bad", "f", 1, 2), "nonfinite", "points"),
        (msgpack.packb({**header, "seq": "three"}), "schema", "seq"),
        (msgpack.packb({**header, "seq": True}), "schema", "seq"),  # issue 13: a bool is not an int
        (encode_cloud(clouds[0], "good", "f", 1, 3), "sensor", "sensor_id"),  # speaks for another sensor
        (msgpack.packb({**header, "sensor_id": "bad/x"}), "schema", "sensor_id"),
    ]
    pub.put(good)
    assert len(out.collect(DetectionsV1, 1)) == 1
    for payload, _, _ in malformed:
        pub.put(payload)
    errors = out.collect(ErrorV1, len(malformed), timeout_s=10)
    assert [(e.code, e.field) for e in errors] == [(c, f) for _, c, f in malformed]
    assert all(e.key == "lidar/bad/points" and e.sensor_id == "bad" and e.reason for e in errors)
    assert errors[1].limit is not None and str(len(clouds[0]) * 16) in errors[1].limit
    pub.put(encode_cloud(clouds[2], "bad", "f", 1, 9))
    (after,) = out.collect(DetectionsV1, 1)
    assert after.seq == 9
    n = len(malformed) + 2
    h = settle(session, worker.worker_id, n)
    (s,) = [s for s in h.sensors if s.sensor_id == "bad"]
    assert (s.received, s.processed, s.rejected, s.dropped) == (n, 2, len(malformed), 0)
    assert "good" not in {s.sensor_id for s in h.sensors}
    assert h.last_error is not None


def test_health_cli_exit_codes(worker) -> None:
    cmd = [sys.executable, "-m", "service.cli", "health", "--connect", worker.endpoint, "--timeout", "10"]
    ok = subprocess.run(cmd, cwd=ROOT, env=clean_env(), capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0, ok.stderr
    assert "ready" in ok.stdout
    cmd = [*cmd[:6], "--worker-id", "nobody", "--timeout", "1"]
    missing = subprocess.run(cmd, cwd=ROOT, env=clean_env(), capture_output=True, text=True, timeout=60)
    assert missing.returncode == 1 and "no worker answered" in missing.stderr


def test_slow_model_keeps_staleness_near_one_frame(checkpoint, tmp_path, session_to, clouds) -> None:
    w = start_worker(
        checkpoint, tmp_path, "--max-batch", "1", "--max-wait-ms", "0", "--debug-extra-latency-ms", "250",
        worker_id="slow",
    )  # fmt: skip
    try:
        session = session_to(w.endpoint)
        out = Outputs(session)
        pub = cloud_publisher(session, "fast")
        period = 0.04  # 25 Hz against a model of at most 4 Hz
        n = 40
        stamps = []
        t_next = time.monotonic()
        for seq in range(n):
            stamps.append(time.time_ns())
            pub.put(encode_cloud(clouds[seq % len(clouds)], "fast", "f", stamps[-1], seq))
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))
        h = settle(session, "slow", n, timeout_s=60)
        dets = out.drain(DetectionsV1, 0.5)
        lats = out.drain(LatencyV1, 0.1)
        (s,) = h.sensors
        assert s.received == n and s.received == s.processed + s.dropped + s.rejected
        assert s.dropped > n // 2 and s.rejected == 0  # the model could not keep up: most were dropped
        assert s.last_seq == n - 1  # the newest cloud is the one served last
        seqs = [d.seq for d in dets]
        assert seqs == sorted(seqs) and len(seqs) == s.processed
        assert len(lats) == s.processed
        for lat in lats:
            # When its batch started, the served cloud was the newest one there was: no cloud published more
            # than a frame period earlier was newer (a FIFO would serve ever older clouds).
            started_ns = lat.stamp_ns + (lat.age_ms - lat.service_ms + lat.queue_ms) * 1e6
            newer = [q for q in range(lat.seq + 1, n) if stamps[q] < started_ns - period * 1e9]
            assert not newer, (lat, newer)
    finally:
        assert w.terminate() == 0


def test_sigterm_drains_in_flight_work_and_exits_zero(checkpoint, tmp_path, session_to, clouds) -> None:
    w = start_worker(
        checkpoint, tmp_path, "--debug-extra-latency-ms", "1500", "--max-wait-ms", "0", worker_id="drain"
    )
    session = session_to(w.endpoint)
    out = Outputs(session)
    pub = cloud_publisher(session, "d")
    pub.put(encode_cloud(clouds[0], "d", "f", 1, 0))
    time.sleep(0.4)  # received and inside the (slow) model
    w.proc.send_signal(signal.SIGTERM)
    assert w.proc.wait(30) == 0, w.log()
    dets = out.drain(DetectionsV1, 1.0)
    states = [m.state for m in out.drain(HealthV1, 0.1)]
    assert [d.seq for d in dets] == [0]
    assert "draining" in states and states[-1] == "stopped"
    assert "stopped (drained)" in w.log()


def _start_stuck_worker(tmp_path, worker_id: str, drain_s: float) -> WorkerProcess:
    """tests/service/slow_worker.py in its own process (its model never returns), ready on a free port."""
    port = free_port()
    log_path = tmp_path / f"stuck-{worker_id}.log"
    cmd = [sys.executable, str(ROOT / "tests/service/slow_worker.py"), f"tcp/127.0.0.1:{port}", worker_id]
    with open(log_path, "w") as log:
        proc = subprocess.Popen([*cmd, str(drain_s)], cwd=ROOT, env=clean_env(), stdout=log, stderr=log)
    w = WorkerProcess(proc, port, worker_id, log_path)
    deadline = time.monotonic() + 60
    while "ready:" not in w.log():
        assert proc.poll() is None and time.monotonic() < deadline, w.log()
        time.sleep(0.05)
    return w


def _stuck_batch(w: WorkerProcess, session_to, clouds) -> Outputs:
    session = session_to(w.endpoint)
    out = Outputs(session)
    pub = cloud_publisher(session, "st")
    pub.put(encode_cloud(clouds[0], "st", "f", 1, 0))
    deadline = time.monotonic() + 30
    while True:  # bounded poll until the cloud is inside the model
        hs = query_health(session, w.worker_id, 2.0)
        if hs and any(s.in_flight for s in hs[0].sensors):
            return out
        assert time.monotonic() < deadline, (hs, w.log())
        time.sleep(0.05)


def test_sigterm_with_a_batch_stuck_past_the_drain_timeout_shuts_down_cleanly(
    tmp_path, session_to, clouds
) -> None:
    """Issue 13 defect 4: the drain times out with a batch in the model. No abort (it was exit -6); the
    batch is counted as dropped, "stopped" is published with exact counters, the session closes, exit 1."""
    w = _start_stuck_worker(tmp_path, "stuck", 1.0)
    try:
        out = _stuck_batch(w, session_to, clouds)
        w.proc.send_signal(signal.SIGTERM)
        assert w.proc.wait(30) == 1, w.log()
    finally:
        if w.proc.poll() is None:
            w.proc.kill()
    log = w.log()
    assert "terminate called" not in log and "Traceback" not in log, log
    assert "stopped (drain timed out)" in log and "session closed" in log, log
    health = out.drain(HealthV1, 1.0)
    assert health and health[-1].state == "stopped", [h.state for h in health]
    (s,) = health[-1].sensors
    assert (s.received, s.processed, s.dropped, s.in_flight, s.queue_depth) == (1, 0, 1, 0, 0), s
    assert out.drain(DetectionsV1, 0.1) == [] and out.drain(ErrorV1, 0.1) == []


def test_second_signal_exits_at_once(tmp_path, session_to, clouds) -> None:
    """A second signal cuts a long drain short (exit 130) but still publishes "stopped" and closes."""
    w = _start_stuck_worker(tmp_path, "hard", 100.0)
    try:
        out = _stuck_batch(w, session_to, clouds)
        w.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 30
        while not any(h.state == "draining" for h in out.drain(HealthV1, 0.1)):
            assert time.monotonic() < deadline, w.log()
        assert w.proc.poll() is None  # still draining (100 s allowed)
        w.proc.send_signal(signal.SIGTERM)
        assert w.proc.wait(30) == 130, w.log()
    finally:
        if w.proc.poll() is None:
            w.proc.kill()
    log = w.log()
    assert "terminate called" not in log and "second signal" in log and "session closed" in log, log
    health = out.drain(HealthV1, 1.0)
    assert health and health[-1].state == "stopped", [h.state for h in health]
    (s,) = health[-1].sensors
    assert (s.received, s.dropped, s.in_flight) == (1, 1, 0), s


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--checkpoint", "/nonexistent/model.pt"], "does not exist"),
        (["--max-batch", "0"], "max_batch"),
        (["--mode", "client", "--connect", "tcp/127.0.0.1:9"], "router running and reachable"),
        (["--sensors", "{not json"], "not valid JSON"),
    ],
)
def test_run_reports_startup_errors_and_exits_2(args: list[str], needle: str) -> None:
    cmd = [sys.executable, "-m", "service.cli", "run", "--listen", "tcp/127.0.0.1:0", *args]
    res = subprocess.run(cmd, cwd=ROOT, env=clean_env(), capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, res.stderr
    assert needle in res.stderr and "Traceback" not in res.stderr


def test_cli_publish_and_echo_show_detections_flowing(worker, session_to) -> None:
    """publish -> worker -> echo through the CLIs. Latest-wins may drop a frame under load (issue 13,
    defect 6), so this checks what holds in every schedule: echo prints a strictly increasing subsequence of
    the published seqs with real content, and the worker's counters account for all three clouds."""
    base = [sys.executable, "-m", "service.cli"]
    echo = subprocess.Popen(
        [*base, "echo", "--connect", worker.endpoint, "--count", "3", "--duration", "30", "--no-health"],
        cwd=ROOT, env=clean_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        time.sleep(1.0)  # let echo subscribe (the publisher waits for the worker, not for echo)
        pub = subprocess.run(
            [*base, "publish", "--connect", worker.endpoint, "--sensor", "cli", "--count", "3", "--rate", "2",
             "--max-points", "3000"],
            cwd=ROOT, env=clean_env(), capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert pub.returncode == 0, pub.stderr
        assert "sent {'cli': 3}" in pub.stderr
        stdout, stderr = echo.communicate(timeout=90)
    finally:
        if echo.poll() is None:
            echo.kill()
    assert echo.returncode == 0, stderr
    rows = [line.split() for line in stdout.splitlines() if line.startswith("cli ")]
    seqs = [int(r[1]) for r in rows]
    assert seqs and all(a < b for a, b in zip(seqs, seqs[1:], strict=False)), stdout
    assert set(seqs) <= {0, 1, 2} and 2 in seqs, stdout  # the newest cloud is never dropped
    for r in rows:  # sensor seq boxes age_ms infer_ms batch classes...
        boxes, infer_ms, batch = int(r[2]), float(r[4]), int(r[5])
        assert boxes >= 0 and infer_ms > 0 and batch >= 1, r
    session = session_to(worker.endpoint)
    deadline = time.monotonic() + 30
    while True:
        (h,) = query_health(session, worker.worker_id, 2.0)
        (s,) = [s for s in h.sensors if s.sensor_id == "cli"]
        if (s.received == 3 and s.queue_depth == 0 and s.in_flight == 0) or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    assert (s.received, s.rejected, s.not_owned, s.queue_depth, s.in_flight) == (3, 0, 0, 0, 0), s
    assert s.received == s.processed + s.dropped and s.processed >= len(seqs) and s.last_seq == 2, s


def test_demo_runs_end_to_end_and_exits_zero(checkpoint) -> None:
    cmd = [
        sys.executable,
        "-m",
        "service.cli",
        "demo",
        "--frames",
        "4",
        "--max-points",
        "4000",
        "--view",
        "0",
    ]
    cmd += ["--checkpoint", str(checkpoint)]  # no --rate: the demo times a sweep and sizes the rate
    res = subprocess.run(cmd, cwd=ROOT, env=clean_env(), capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stdout + res.stderr
    text = res.stdout
    assert "fsd-service demo summary" in text
    assert "sized to this machine: a timed sweep took" in text
    # the live table: a header, then rows whose age is filled in from the paired LatencyV1
    table = res.stderr.split(DETECTIONS_HEADER, 1)[1].splitlines()
    rows = [line.split() for line in table if line.startswith("front ")]
    assert rows and all(float(r[3]) >= 0 and float(r[4]) > 0 for r in rows), table
    frames_in = int(text.split("frames in")[1].split()[0])
    frames_out = int(text.split("frames out")[1].split()[0])
    dropped = int(text.split("dropped")[1].split()[0])
    assert frames_in == 4 and frames_out >= 1 and frames_out + dropped == frames_in
    assert "worker exit code 0" in text and "detections" in text
    # the demo served the Foxglove live view on a real port while it ran
    port = int(res.stderr.split("Foxglove live view on ws://127.0.0.1:")[1].split()[0])
    assert port > 0
