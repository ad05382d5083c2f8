"""service.client: typed DetectionsV1 consumer over a real zenoh session on loopback, without torch.

A bus session listens on 127.0.0.1 (free port, multicast scouting off) and publishes DetectionsV1 JSON
built from the schemas; the client connects to it. Every wait is bounded.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import pytest
import zenoh
from service_helpers import ROOT, clean_env, free_port

from schemas import BoxV1, DetectionsV1, FrameTimingV1, ModelInfoV1
from service.client import DetectionsClient, on_detections
from service.settings import load_client_settings
from service.transport import JSON, open_session


def detections(seq: int, sensor: str = "top") -> DetectionsV1:
    box = BoxV1(label="car", label_id=0, score=0.9, x=10.0 + seq, y=1.0, z=0.8, l=4.5, w=1.9, h=1.6, yaw=0.1)
    return DetectionsV1(
        sensor_id=sensor, frame_id="lidar", stamp_ns=1_700_000_000_000_000_000 + seq, seq=seq, worker_id="w0",
        model=ModelInfoV1(name="FSD", version="0.1.0", preset="cpu", device="cpu"),
        class_names=("car", "truck", "bus", "pedestrian", "cyclist"), boxes=(box,),
        timing=FrameTimingV1(decode_ms=0.1, queue_ms=0.2, batch_size=1, infer_ms=30.0),
    )  # fmt: skip


@pytest.fixture
def bus():
    """(endpoint, publish(bytes)) of a listening peer session on loopback."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(load_client_settings(listen=[endpoint], connect=[]))
    pub = session.declare_publisher(
        "fsd/detections", encoding=JSON, congestion_control=zenoh.CongestionControl.BLOCK
    )
    yield endpoint, lambda payload: pub.put(payload)
    pub.undeclare()
    session.close()


def connected(client: DetectionsClient, publish, timeout_s: float = 15.0) -> None:
    """Publish a probe until the client receives one, then drain what is left of the probes."""
    deadline = time.monotonic() + timeout_s
    while True:
        publish(detections(999_999).model_dump_json())
        try:
            client.get(timeout_s=0.2)
            break
        except TimeoutError:
            assert time.monotonic() < deadline, "client never received a probe"
    for _ in client.iter(timeout_s=0.5):
        pass


def test_iterator_yields_validated_detections_and_skips_invalid(bus):
    endpoint, publish = bus
    with DetectionsClient(connect=[endpoint]) as client:
        connected(client, publish)
        sent = [detections(seq) for seq in range(5)]
        publish(sent[0].model_dump_json())
        publish(b"{not json")
        publish(detections(1).model_dump_json().replace('"seq":1', '"seq":-1'))  # breaks seq >= 0
        for det in sent[1:]:
            publish(det.model_dump_json())
        got = list(client.iter(timeout_s=2.0))  # ends 2 s after the last message
        assert got == sent and all(isinstance(d, DetectionsV1) for d in got)
        assert client.invalid == 2 and "DetectionsV1" in (client.last_invalid or "")
        with pytest.raises(TimeoutError, match="within 0.1 s"):
            client.get(timeout_s=0.1)


def test_bounded_queue_drops_the_oldest(bus):
    endpoint, publish = bus
    with DetectionsClient(connect=[endpoint], max_queue=2) as client:
        connected(client, publish)
        before = client.dropped
        for seq in range(10):
            publish(detections(seq).model_dump_json())
        deadline = time.monotonic() + 10
        while client.dropped - before < 8 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert client.dropped - before == 8
        assert [d.seq for d in client.iter(timeout_s=0.5)] == [8, 9]  # latest wins


def test_close_wakes_a_blocked_consumer_and_leaves_a_given_session_open(bus):
    endpoint, publish = bus
    session = open_session(load_client_settings(connect=[endpoint], listen=[]))
    try:
        client = DetectionsClient(session=session)
        got: list = []
        consumer = threading.Thread(target=lambda: got.extend(client))  # no timeout: until closed
        consumer.start()
        time.sleep(0.2)
        client.close()
        consumer.join(5)
        assert not consumer.is_alive() and got == []
        with pytest.raises(EOFError):
            client.get(timeout_s=1)
        client.close()  # twice is fine
        assert not session.is_closed()
    finally:
        session.close()


def test_callback_form_runs_off_the_zenoh_thread(bus):
    endpoint, publish = bus
    got: list[DetectionsV1] = []
    threads: set[str] = set()

    def callback(det: DetectionsV1) -> None:
        threads.add(threading.current_thread().name)
        if det.seq == 3:
            raise RuntimeError("a consumer bug")
        got.append(det)

    with on_detections(callback, connect=[endpoint]) as handle:
        deadline = time.monotonic() + 15
        while not got and time.monotonic() < deadline:  # until connected
            publish(detections(999_999).model_dump_json())
            time.sleep(0.1)
        got.clear()
        for seq in range(5):
            publish(detections(seq).model_dump_json())
        deadline = time.monotonic() + 10
        while len([d for d in got if d.seq < 999_999]) < 4 and time.monotonic() < deadline:
            time.sleep(0.02)
    assert [d.seq for d in got if d.seq < 999_999] == [0, 1, 2, 4]
    assert handle.errors == 1 and threads == {"fsd-detections-callback"}
    assert not handle._thread.is_alive()


def test_importing_the_client_does_not_import_torch():
    code = "import sys, service.client\nprint(sorted(m for m in ('torch', 'fsd') if m in sys.modules))\n"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=clean_env(), capture_output=True,
                         text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stdout + out.stderr
