"""Live view (issue 14 item 3): Foxglove WebSocket channels and an MCAP recording of the bus.

Clouds (msgpack, built with the codec) and DetectionsV1 / LatencyV1 (built from schemas, no model) flow on a
real loopback zenoh session (127.0.0.1, multicast scouting off); a WebSocket client speaking
``foxglove.sdk.v1`` sees the advertised channels and, once subscribed, SceneUpdate and PointCloud messages,
decoded with the protobuf schemas the server advertises. ``fsd-service view --record`` writes an MCAP file
that the ``mcap`` package reads back with the same channels. Every wait is bounded.
"""

from __future__ import annotations

import base64
import json
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from service_helpers import ROOT, clean_env, free_port

pytest.importorskip("foxglove")
websockets_sync = pytest.importorskip("websockets.sync.client")
pytest.importorskip("google.protobuf")

from foxglove_ws import message_class  # noqa: E402

from schemas import BoxV1, DetectionsV1, FrameTimingV1, HealthV1, LatencyV1, ModelInfoV1  # noqa: E402
from service.codec import encode_cloud  # noqa: E402
from service.health import Monitor  # noqa: E402
from service.settings import load_client_settings  # noqa: E402
from service.transport import JSON, MSGPACK, open_session  # noqa: E402

POINTS = 2000


def _detections(seq: int) -> DetectionsV1:
    boxes = (
        BoxV1(label="car", label_id=0, score=0.9, x=10.0, y=1.0, z=0.8, l=4.2, w=1.8, h=1.6, yaw=0.5),
        BoxV1(label="pedestrian", label_id=3, score=0.55, x=6.0, y=-3.0, z=0.9, l=0.6, w=0.6, h=1.8, yaw=0.0),
    )
    return DetectionsV1(
        sensor_id="front",
        frame_id="velodyne",
        stamp_ns=1_700_000_000_000_000_000 + seq,
        seq=seq,
        worker_id="w",
        model=ModelInfoV1(name="FSD", version="0", preset="cpu", device="cpu"),
        class_names=("car", "truck", "bus", "pedestrian", "cyclist"),
        boxes=boxes,
        timing=FrameTimingV1(decode_ms=0.1, queue_ms=0.1, batch_size=1, infer_ms=10.0),
    )


def _latency(seq: int) -> LatencyV1:
    return LatencyV1(
        worker_id="w",
        sensor_id="front",
        seq=seq,
        stamp_ns=1_700_000_000_000_000_000 + seq,
        decode_ms=0.1,
        queue_ms=0.1,
        batch_size=1,
        infer_ms=10.0,
        publish_ms=0.1,
        service_ms=10.3,
        age_ms=12.0,
    )


@contextmanager
def _bus_publishing(port: int) -> Iterator[threading.Event]:
    """A peer listening on 127.0.0.1:port that publishes a cloud, its detections and latency at ~20 Hz."""
    rng = np.random.default_rng(0)
    cloud = rng.uniform([-20, -20, -2, 0], [20, 20, 2, 1], size=(POINTS, 4)).astype(np.float32)
    stop = threading.Event()
    session = open_session(load_client_settings(listen=[f"tcp/127.0.0.1:{port}"], connect=[]))

    monitor = Monitor("w", warn_ms=200.0, error_after_ms=1000.0, max_batch=1, max_wait_ms=5.0)

    def loop() -> None:
        seq = 0
        deadline = time.monotonic() + 60.0  # bounded even if the test forgets to stop it
        while not stop.is_set() and time.monotonic() < deadline:
            stamp = 1_700_000_000_000_000_000 + seq
            session.put(
                "lidar/front/points", encode_cloud(cloud, "front", "velodyne", stamp, seq), encoding=MSGPACK
            )
            session.put("fsd/detections", _detections(seq).model_dump_json(), encoding=JSON)
            session.put("fsd/latency", _latency(seq).model_dump_json(), encoding=JSON)
            if seq % 5 == 0:
                session.put("fsd/health", monitor.health().model_dump_json(), encoding=JSON)
            seq += 1
            stop.wait(0.05)

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    try:
        yield stop
    finally:
        stop.set()
        thread.join(5.0)
        session.close()


def _check_scene_update(update) -> None:
    """The SceneUpdate of _detections: all previous boxes deleted, one cube + text per box, class colours."""
    assert len(update.deletions) == 1 and len(update.entities) == 2
    car, ped = update.entities
    assert car.frame_id == "velodyne" and car.id == "front/0"
    assert len(car.cubes) == 1 and len(car.texts) == 1 and car.texts[0].text == "car 0.90"
    assert ped.texts[0].text == "pedestrian 0.55"
    cube = car.cubes[0]
    assert (cube.size.x, cube.size.y, cube.size.z) == pytest.approx((4.2, 1.8, 1.6))
    assert (cube.pose.position.x, cube.pose.position.y, cube.pose.position.z) == pytest.approx(
        (10.0, 1.0, 0.8)
    )
    assert cube.pose.orientation.z == pytest.approx(
        np.sin(0.25)
    ) and cube.pose.orientation.w == pytest.approx(np.cos(0.25))
    assert cube.color != ped.cubes[0].color  # coloured by class
    assert {(kv.key, kv.value) for kv in car.metadata} == {("class", "car"), ("score", "0.900")}


def _check_point_cloud(cloud) -> None:
    assert cloud.frame_id == "velodyne" and cloud.point_stride == 16
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "intensity"]
    assert [f.offset for f in cloud.fields] == [0, 4, 8, 12]
    assert len(cloud.data) == POINTS * 16


def _advertised(ws, topics: set[str], timeout_s: float = 20.0) -> dict[str, dict]:
    """Channels advertised by the server (topic -> channel) once every topic of ``topics`` is there."""
    channels: dict[str, dict] = {}
    deadline = time.monotonic() + timeout_s
    while not topics <= channels.keys():
        left = deadline - time.monotonic()
        assert left > 0, f"advertised only {sorted(channels)} within {timeout_s} s"
        try:
            msg = ws.recv(timeout=left)
        except TimeoutError:
            continue
        if isinstance(msg, str):
            doc = json.loads(msg)
            if doc["op"] == "advertise":
                channels.update({c["topic"]: c for c in doc["channels"]})
    return channels


def _subscribe(ws, subscriptions: dict[int, int]) -> None:
    """Subscribe (subscription id -> channel id) in the foxglove.sdk.v1 protocol."""
    request = [{"id": i, "channelId": c} for i, c in subscriptions.items()]
    ws.send(json.dumps({"op": "subscribe", "subscriptions": request}))


TOPICS = {"/lidar/front/points", "/fsd/detections/front", "/fsd/health", "/fsd/latency"}


def _check_channels(channels: dict[str, dict]) -> None:
    assert channels["/lidar/front/points"]["schemaName"] == "foxglove.PointCloud"
    assert channels["/fsd/detections/front"]["schemaName"] == "foxglove.SceneUpdate"
    assert channels["/lidar/front/points"]["encoding"] == "protobuf"
    assert (channels["/fsd/health"]["encoding"], channels["/fsd/health"]["schemaName"]) == (
        "json",
        "fsd.HealthV1",
    )
    assert channels["/fsd/latency"]["schemaName"] == "fsd.LatencyV1"


def test_websocket_client_sees_channels_and_scene_updates_while_data_flows() -> None:
    from service.view import LiveView

    bus = free_port()
    with _bus_publishing(bus):
        session = open_session(load_client_settings(connect=[f"tcp/127.0.0.1:{bus}"]))
        try:
            with LiveView(session, port=0) as view:
                url = f"ws://127.0.0.1:{view.port}"
                with websockets_sync.connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:
                    assert ws.subprotocol == "foxglove.sdk.v1"
                    channels = _advertised(ws, TOPICS)
                    _check_channels(channels)
                    subs = {1: "/fsd/detections/front", 2: "/lidar/front/points", 3: "/fsd/latency"}
                    by_channel = {channels[t]["id"]: i for i, t in subs.items()}
                    _subscribe(ws, {i: channels[t]["id"] for i, t in subs.items()})
                    got: dict[int, bytes] = {}
                    retried = 0
                    deadline = time.monotonic() + 20.0
                    while len(got) < len(subs) and time.monotonic() < deadline:
                        try:
                            msg = ws.recv(timeout=max(0.01, deadline - time.monotonic()))
                        except TimeoutError:
                            break
                        if isinstance(msg, str) and "Unknown channel ID" in msg and retried < 3:
                            # foxglove-sdk 0.30.3 sends an advertise before it files the channel for the
                            # client: a subscription right after a new channel's advertise can race it
                            channel_id = int(msg.rsplit(":", 1)[1].strip(' "}'))
                            _subscribe(ws, {by_channel[channel_id]: channel_id})
                            retried += 1
                        elif isinstance(msg, bytes) and msg[0] == 1:  # opcode 1: message data
                            (sub_id,) = struct.unpack_from("<I", msg, 1)
                            got.setdefault(sub_id, msg[1 + 4 + 8 :])
                    assert set(got) == set(subs), f"messages only on {sorted(got)} ({retried} retries)"
                stats = view.stats
            update_cls = message_class("foxglove.SceneUpdate", base64.b64decode(channels[subs[1]]["schema"]))
            _check_scene_update(update_cls.FromString(got[1]))
            cloud_cls = message_class("foxglove.PointCloud", base64.b64decode(channels[subs[2]]["schema"]))
            _check_point_cloud(cloud_cls.FromString(got[2]))
            assert LatencyV1.model_validate_json(got[3]).age_ms == 12.0
            assert stats.invalid == 0 and stats.shown["detections"] > 0 and stats.shown["clouds"] > 0
        finally:
            session.close()


def test_cli_view_serves_the_channels_and_records_a_readable_mcap(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    bus, port, record = free_port(), free_port(), tmp_path / "live.mcap"
    cmd = [sys.executable, "-m", "service.cli", "view", "--port", str(port), "--record", str(record)]
    cmd += ["--connect", f"tcp/127.0.0.1:{bus}", "--duration", "60"]
    with _bus_publishing(bus):
        proc = subprocess.Popen(cmd, cwd=ROOT, env=clean_env(), stderr=subprocess.PIPE, text=True)
        try:
            assert proc.stderr is not None
            line = proc.stderr.readline()  # the ready line, once serving
            assert f"ws://127.0.0.1:{port}" in line and str(record) in line, line
            with websockets_sync.connect(
                f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=10
            ) as ws:
                _check_channels(_advertised(ws, TOPICS))
            time.sleep(0.5)  # a few more frames into the recording
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=20)
        finally:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(5)
    assert proc.returncode == 0, err
    assert "invalid 0" in err, err
    with record.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        channels = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        assert set(channels) == TOPICS
        assert channels["/lidar/front/points"].name == "foxglove.PointCloud"
        assert channels["/fsd/detections/front"].name == "foxglove.SceneUpdate"
        assert (
            channels["/fsd/health"].name == "fsd.HealthV1"
            and channels["/fsd/latency"].name == "fsd.LatencyV1"
        )
        counts = {topic: 0 for topic in TOPICS}
        first: dict[str, bytes] = {}
        for _schema, channel, message in reader.iter_messages():
            counts[channel.topic] += 1
            first.setdefault(channel.topic, message.data)
    assert counts["/lidar/front/points"] > 0 and counts["/fsd/detections/front"] > 0, counts
    assert counts["/fsd/latency"] > 0 and counts["/fsd/health"] > 0, counts
    assert HealthV1.model_validate_json(first["/fsd/health"]).worker_id == "w"
    _check_scene_update(
        message_class("foxglove.SceneUpdate", channels["/fsd/detections/front"].data).FromString(
            first["/fsd/detections/front"]
        )
    )
    _check_point_cloud(
        message_class("foxglove.PointCloud", channels["/lidar/front/points"].data).FromString(
            first["/lidar/front/points"]
        )
    )
