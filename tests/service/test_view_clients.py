"""Live view clients (issue 27 points 2 and 7): both Foxglove subprotocols, and ROS 2 clouds beside ours.

foxglove-sdk 0.30 alone refuses a client offering only ``foxglove.websocket.v1`` (HTTP 400); the view's
public port accepts it and ``foxglove.sdk.v1`` and relays the same frames. A rmw_zenoh style PointCloud2
(CDR written by rosbags, rmw_zenoh's key and attachment) reaches the view as a ``foxglove.PointCloud`` on its
ROS topic name, next to a PointCloudV1 cloud on ``lidar/front/points``. Real zenoh sessions on 127.0.0.1
(multicast scouting off), real sockets, a real `websockets` client; every wait is bounded.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np
import pytest
from service_helpers import ROOT, clean_env, free_port

pytest.importorskip("foxglove")
websockets_sync = pytest.importorskip("websockets.sync.client")
pytest.importorskip("google.protobuf")

from foxglove_ws import decode, first_messages  # noqa: E402
from websockets.exceptions import InvalidStatus  # noqa: E402

from schemas import BoxV1, DetectionsV1, FrameTimingV1, ModelInfoV1  # noqa: E402
from service import ros2  # noqa: E402
from service.codec import encode_cloud  # noqa: E402
from service.settings import load_client_settings  # noqa: E402
from service.transport import JSON, MSGPACK, open_session  # noqa: E402

STAMP_NS = 1_700_000_000_250_000_000
POINTS = 1500


def _detections(seq: int) -> DetectionsV1:
    return DetectionsV1(
        sensor_id="front",
        frame_id="velodyne",
        stamp_ns=STAMP_NS + seq,
        seq=seq,
        worker_id="w",
        model=ModelInfoV1(name="FSD", version="0", preset="cpu", device="cpu"),
        class_names=("car", "truck", "bus", "pedestrian", "cyclist"),
        boxes=(BoxV1(label="car", label_id=0, score=0.8, x=9.0, y=2.0, z=0.8, l=4.0, w=1.8, h=1.5, yaw=0.3),),
        timing=FrameTimingV1(decode_ms=0.1, queue_ms=0.1, batch_size=1, infer_ms=10.0),
    )


def _native_cloud() -> np.ndarray:
    rng = np.random.default_rng(3)
    return rng.uniform([-20, -20, -2, 0], [20, 20, 2, 1], size=(POINTS, 4)).astype(np.float32)


def _velodyne_pointcloud2(points: np.ndarray, frame_id: str, stamp_ns: int) -> bytes:
    """CDR of a PointCloud2 laid out as velodyne_driver does: x y z intensity float32, ring uint16, time float32
    in a 22-byte point padded to 32 (rosbags writes the same bytes a ROS 2 publisher sends)."""
    store = ros2.typestore()
    types = store.types
    n = len(points)
    rows = np.zeros((n, 32), dtype=np.uint8)
    rows[:, 0:16] = points.astype("<f4").view(np.uint8).reshape(n, 16)
    rows[:, 16:18] = (np.arange(n) % 32).astype("<u2").view(np.uint8).reshape(n, 2)
    rows[:, 18:22] = np.linspace(0, 0.1, n, dtype="<f4").view(np.uint8).reshape(n, 4)
    pf = types["sensor_msgs/msg/PointField"]
    float32, uint16 = 7, 4
    fields = [("x", 0, float32), ("y", 4, float32), ("z", 8, float32), ("intensity", 12, float32)]
    fields += [("ring", 16, uint16), ("time", 18, float32)]
    header = types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9),
        frame_id=frame_id,
    )
    msg = types[ros2.POINTCLOUD2](
        header=header,
        height=1,
        width=n,
        fields=[pf(name=name, offset=off, datatype=dt, count=1) for name, off, dt in fields],
        is_bigendian=False,
        point_step=32,
        row_step=32 * n,
        data=rows.reshape(-1),
        is_dense=True,
    )
    return bytes(store.serialize_cdr(msg, ros2.POINTCLOUD2))


@contextmanager
def _bus(port: int, publish: Callable[[object, int], None]) -> Iterator[None]:
    """A zenoh peer listening on 127.0.0.1:port that calls publish(session, seq) at about 20 Hz (bounded)."""
    session = open_session(load_client_settings(listen=[f"tcp/127.0.0.1:{port}"], connect=[]))
    stop = threading.Event()

    def loop() -> None:
        seq = 0
        deadline = time.monotonic() + 90.0  # bounded even if the test forgets to stop it
        while not stop.is_set() and time.monotonic() < deadline:
            publish(session, seq)
            seq += 1
            stop.wait(0.05)

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(5.0)
        session.close()


def _publish_ours(session, seq: int) -> None:
    cloud = encode_cloud(_native_cloud(), "front", "velodyne", STAMP_NS + seq, seq)
    session.put("lidar/front/points", cloud, encoding=MSGPACK)
    session.put("fsd/detections", _detections(seq).model_dump_json(), encoding=JSON)


@contextmanager
def _view(bus_port: int) -> Iterator[object]:
    """An in-process LiveView on a free port, as a zenoh client of the peer at bus_port."""
    from service.view import LiveView, view_session_settings

    settings, extra = view_session_settings(load_client_settings(connect=[f"tcp/127.0.0.1:{bus_port}"]))
    assert settings.mode == "client"
    session = open_session(settings, extra)
    try:
        with LiveView(session, port=0) as view:
            yield view
    finally:
        session.close()


def _check_cloud_and_boxes(channels: dict[str, dict], got: dict[str, bytes]) -> None:
    cloud_channel, boxes_channel = channels["/lidar/front/points"], channels["/fsd/detections/front"]
    assert cloud_channel["schemaName"] == "foxglove.PointCloud"
    assert boxes_channel["schemaName"] == "foxglove.SceneUpdate"
    cloud = decode(cloud_channel, got["/lidar/front/points"])
    assert cloud.frame_id == "velodyne" and cloud.point_stride == 16 and len(cloud.data) == POINTS * 16
    assert np.array_equal(np.frombuffer(cloud.data, dtype="<f4").reshape(-1, 4), _native_cloud())
    update = decode(boxes_channel, got["/fsd/detections/front"])
    assert [e.id for e in update.entities] == ["front/0"] and update.entities[0].frame_id == "velodyne"
    assert update.entities[0].texts[0].text == "car 0.80"


@pytest.mark.parametrize("offered", [["foxglove.websocket.v1"], ["foxglove.sdk.v1"]])
def test_either_subprotocol_connects_and_receives_point_clouds_and_scene_updates(offered) -> None:
    bus = free_port()
    with _bus(bus, _publish_ours), _view(bus) as view:
        url = f"ws://127.0.0.1:{view.port}"
        with websockets_sync.connect(url, subprotocols=offered, open_timeout=10, max_size=None) as ws:
            assert ws.subprotocol == offered[0]
            hello = ws.recv(timeout=10)
            assert isinstance(hello, str) and '"op":"serverInfo"' in hello.replace(" ", ""), hello[:200]
            topics = {"/lidar/front/points", "/fsd/detections/front"}
            channels, got = first_messages(ws, topics, timeout_s=30.0)
        _check_cloud_and_boxes(channels, got)


def test_sdk_alone_refuses_websocket_v1_and_the_view_prefers_sdk_v1() -> None:
    """Why the relay exists (the SDK port answers 400), and what it picks when a client offers both."""
    bus = free_port()
    with _bus(bus, _publish_ours), _view(bus) as view:
        with pytest.raises(InvalidStatus) as refused:
            with websockets_sync.connect(
                f"ws://127.0.0.1:{view.sdk_port}", subprotocols=["foxglove.websocket.v1"], open_timeout=10
            ):
                pass
        assert refused.value.response.status_code == 400
        with websockets_sync.connect(
            f"ws://127.0.0.1:{view.port}",
            subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"],
            open_timeout=10,
        ) as ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
        with pytest.raises(InvalidStatus) as other:
            with websockets_sync.connect(
                f"ws://127.0.0.1:{view.port}", subprotocols=["example.v1"], open_timeout=10
            ):
                pass
        assert other.value.response.status_code == 400


def test_ros2_pointcloud2_reaches_the_view_as_a_point_cloud_beside_our_clouds() -> None:
    """`fsd-service view --ros2-domain 7` (a process) shows /lidar/top from rmw_zenoh keys and lidar/front/points."""
    rng = np.random.default_rng(11)
    ros_points = rng.uniform([-30, -30, -2, 0], [30, 30, 3, 255], size=(900, 4)).astype(np.float32)
    key = ros2.publication_key("/lidar/top", ros2.POINTCLOUD2, domain=7)
    assert key.startswith("7/lidar/top/sensor_msgs::msg::dds_::PointCloud2_/RIHS01_")
    gid = bytes(range(16))

    def publish(session, seq: int) -> None:
        _publish_ours(session, seq)
        payload = _velodyne_pointcloud2(ros_points, "os_sensor", STAMP_NS + seq)
        session.put(key, payload, attachment=ros2.encode_attachment(seq + 1, STAMP_NS + seq, gid))
        # the same topic in another domain must not show
        session.put(ros2.publication_key("/lidar/other", ros2.POINTCLOUD2, domain=3), payload)

    bus, port = free_port(), free_port()
    cmd = [sys.executable, "-m", "service.cli", "view", "--port", str(port), "--ros2-domain", "7"]
    cmd += ["--connect", f"tcp/127.0.0.1:{bus}", "--duration", "60"]
    with _bus(bus, publish):
        proc = subprocess.Popen(cmd, cwd=ROOT, env=clean_env(), stderr=subprocess.PIPE, text=True)
        try:
            assert proc.stderr is not None
            line = proc.stderr.readline()  # the ready line, once serving
            assert f"ws://127.0.0.1:{port}" in line and "domain 7" in line, line
            with websockets_sync.connect(
                f"ws://127.0.0.1:{port}",
                subprotocols=["foxglove.websocket.v1"],
                open_timeout=10,
                max_size=None,
            ) as ws:
                topics = {"/lidar/top", "/lidar/front/points", "/fsd/detections/front"}
                channels, got = first_messages(ws, topics, timeout_s=40.0)
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=20)
        finally:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(5)
    assert proc.returncode == 0, err
    assert "/lidar/other" not in channels, sorted(channels)
    assert channels["/lidar/top"]["schemaName"] == "foxglove.PointCloud"
    cloud = decode(channels["/lidar/top"], got["/lidar/top"])
    assert cloud.frame_id == "os_sensor" and cloud.point_stride == 16
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "intensity"]
    stamp_ns = cloud.timestamp.seconds * 10**9 + cloud.timestamp.nanos  # header.stamp of one of the sweeps
    assert 0 <= stamp_ns - STAMP_NS < 10_000, stamp_ns
    assert np.array_equal(np.frombuffer(cloud.data, dtype="<f4").reshape(-1, 4), ros_points)
    _check_cloud_and_boxes(channels, got)
    assert "invalid 0" in err and "ROS 2 clouds" in err, err
