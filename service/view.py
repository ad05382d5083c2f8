"""Live view: the bus's clouds, boxes, health and latency as a Foxglove WebSocket server (and MCAP file).

``fsd-service view`` joins the bus like the other tools (as a zenoh client by default, so that a worker it
connects to routes every publisher's clouds to it) and serves, with the ``foxglove-sdk`` package:

- ``/lidar/<sensor>/points``: ``foxglove.PointCloud`` of every cloud on ``lidar/*/points``, in the sensor's
  own frame (``frame_id`` of the cloud), every column as a float32 field (the wire bytes are passed as is:
  PointCloudV1 points are little-endian float32 rows, which is Foxglove's packed layout);
- ``<ROS 2 topic>`` (e.g. ``/lidar/top``): ``foxglove.PointCloud`` of every ``sensor_msgs/msg/PointCloud2``
  on the rmw_zenoh keys of one ROS domain, decoded with service.ros2 to x, y, z, intensity float32 in the
  message's ``header.frame_id``;
- ``/fsd/detections/<sensor>``: ``foxglove.SceneUpdate`` per DetectionsV1: it deletes the previous boxes
  and adds one entity per box (a cube coloured by class, a text ``<class> <score>`` above it), in the
  frame the boxes came in (the cloud's ``frame_id``), so clouds and boxes overlay without transforms;
- ``/fsd/health`` and ``/fsd/latency``: the HealthV1 / LatencyV1 JSON as published, with their JSON Schemas.

Channels of a sensor are created (and advertised) when its first message arrives. ``record`` writes the
same channels to an MCAP file (``foxglove.open_mcap`` on the same context).

Subprotocols: foxglove-sdk 0.30 accepts only ``foxglove.sdk.v1`` and answers HTTP 400 to a client that
offers only ``foxglove.websocket.v1`` (the @foxglove/ws-protocol client and apps built on it). The two names
carry the same framing today (the ws-protocol spec of ``foxglove.websocket.v1``: JSON text ops, binary
messages with a 1-byte opcode), so the SDK server listens on a loopback port of its own and a small relay
(``websockets``) serves the public port: it accepts either subprotocol and passes every frame, text or
binary, unchanged in both directions (one SDK connection per client).

Zenoh is an edge (docs/ARCHITECTURE.md §4.1): the zenoh callbacks only store the payload bytes and
notify; a dispatcher thread decodes and logs to Foxglove. Clouds are latest-wins per sensor (a viewer wants
the newest sweep), the small messages go through a bounded queue; whatever is replaced or pushed out is
counted in ``stats``.
Requires ``foxglove-sdk`` (a dependency of the project); it imports no torch.
"""

from __future__ import annotations

import collections
import json
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import zenoh
from pydantic import BaseModel

from schemas import DetectionsV1, HealthV1, LatencyV1
from service.codec import CloudRejected, CodecLimits, decode_cloud
from service.settings import ClientSettings, StartupError
from service.transport import open_session, sensor_from_key

#: WebSocket subprotocols the view accepts, in order of preference (it picks the first one the client offers).
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
#: The only one foxglove-sdk 0.30's own server accepts (the relay speaks it to the SDK).
SDK_SUBPROTOCOL = "foxglove.sdk.v1"
#: Largest message a client may send (subscribe / unsubscribe JSON are tiny; client publish is not offered).
MAX_CLIENT_MESSAGE = 1 << 20
#: Frames the relay buffers per client from the SDK server before it stops reading (TCP back-pressure then
#: reaches the SDK server, which queues and drops per client as it does for a slow client).
RELAY_QUEUE = 4

#: RGBA per class name (alpha for the cube; the text is opaque); unknown classes get grey.
CLASS_COLOURS: dict[str, tuple[float, float, float, float]] = {
    "car": (0.10, 0.55, 1.00, 0.45),
    "truck": (1.00, 0.60, 0.05, 0.45),
    "bus": (0.85, 0.20, 0.85, 0.45),
    "pedestrian": (1.00, 0.15, 0.15, 0.45),
    "cyclist": (0.10, 0.85, 0.30, 0.45),
}
OTHER_COLOUR = (0.7, 0.7, 0.7, 0.45)


@dataclass(frozen=True)
class ViewKeys:
    """Bus keys the view listens to (the worker's defaults)."""

    clouds: str = "lidar/*/points"
    #: rmw_zenoh PointCloud2 keys (service.ros2 layout) or None; see ros2_cloud_key.
    ros2_clouds: str | None = "0/**/sensor_msgs::msg::dds_::PointCloud2_/*"
    detections: str = "fsd/detections"
    health: str = "fsd/health"
    latency: str = "fsd/latency"


@dataclass
class ViewStats:
    """What the view saw: per stream ``received`` / ``shown``; ``replaced`` clouds (a newer one came first),
    ``overflow`` small messages pushed out of the queue, ``invalid`` payloads (with the last reason)."""

    received: collections.Counter[str] = field(default_factory=collections.Counter)
    shown: collections.Counter[str] = field(default_factory=collections.Counter)
    replaced: int = 0
    overflow: int = 0
    invalid: int = 0
    last_invalid: str | None = None


def ros2_cloud_key(domain: int = 0) -> str:
    """Key expression of every rmw_zenoh ``sensor_msgs/msg/PointCloud2`` publisher in a ROS domain (any hash)."""
    from service.ros2 import POINTCLOUD2, dds_type_name

    if isinstance(domain, bool) or not isinstance(domain, int) or not 0 <= domain <= 232:
        raise StartupError(f"ROS domain id {domain!r} is not an integer in [0, 232]")
    return f"{domain}/**/{dds_type_name(POINTCLOUD2)}/*"


def cloud_topic(sensor_id: str) -> str:
    return f"/lidar/{sensor_id}/points"


def boxes_topic(sensor_id: str) -> str:
    return f"/fsd/detections/{sensor_id}"


def _timestamp(stamp_ns: int) -> Any:
    from foxglove.messages import Timestamp

    return Timestamp(stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)


def point_cloud(fields: tuple[str, ...], points: bytes, frame_id: str, stamp_ns: int) -> Any:
    """``foxglove.PointCloud`` of little-endian float32 rows [N, F] with columns ``fields``."""
    from foxglove.messages import PackedElementField, PackedElementFieldNumericType, PointCloud

    f32 = PackedElementFieldNumericType.Float32
    return PointCloud(
        timestamp=_timestamp(stamp_ns),
        frame_id=frame_id,
        pose=_pose(0.0, 0.0, 0.0, 0.0),
        point_stride=4 * len(fields),
        fields=[PackedElementField(name=name, offset=4 * j, type=f32) for j, name in enumerate(fields)],
        data=points,
    )


def _pose(x: float, y: float, z: float, yaw: float) -> Any:
    from foxglove.messages import Pose, Quaternion, Vector3

    return Pose(
        position=Vector3(x=x, y=y, z=z),
        orientation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)),  # about +z
    )


def scene_update(msg: DetectionsV1) -> Any:
    """``foxglove.SceneUpdate``: delete the sensor's previous boxes, then one entity per box of ``msg``.

    Each entity (id ``<sensor>/<i>``) holds a cube at the gravity centre (size l, w, h; yaw about z),
    coloured by class, and a billboard text ``<class> <score>`` just above it; metadata has both.
    """
    from foxglove.messages import (
        Color,
        CubePrimitive,
        KeyValuePair,
        SceneEntity,
        SceneEntityDeletion,
        SceneEntityDeletionType,
        SceneUpdate,
        TextPrimitive,
        Vector3,
    )

    ts = _timestamp(msg.stamp_ns)
    entities = []
    for i, b in enumerate(msg.boxes):
        r, g, bl, a = CLASS_COLOURS.get(b.label, OTHER_COLOUR)
        entities.append(
            SceneEntity(
                timestamp=ts,
                frame_id=msg.frame_id,
                id=f"{msg.sensor_id}/{i}",
                metadata=[
                    KeyValuePair(key="class", value=b.label),
                    KeyValuePair(key="score", value=f"{b.score:.3f}"),
                ],
                cubes=[
                    CubePrimitive(
                        pose=_pose(b.x, b.y, b.z, b.yaw),
                        size=Vector3(x=b.l, y=b.w, z=b.h),
                        color=Color(r=r, g=g, b=bl, a=a),
                    )
                ],
                texts=[
                    TextPrimitive(
                        pose=_pose(b.x, b.y, b.z + b.h / 2 + 0.4, 0.0),
                        billboard=True,
                        font_size=14.0,
                        scale_invariant=True,
                        color=Color(r=r, g=g, b=bl, a=1.0),
                        text=f"{b.label} {b.score:.2f}",
                    )
                ],
            )
        )
    deletion = SceneEntityDeletion(timestamp=ts, type=SceneEntityDeletionType.All)
    return SceneUpdate(deletions=[deletion], entities=entities)


def _json_channel(topic: str, model: type[BaseModel], context: Any) -> Any:
    import foxglove

    schema = foxglove.Schema(
        name=f"fsd.{model.__name__}",
        encoding="jsonschema",
        data=json.dumps(model.model_json_schema()).encode(),
    )
    return foxglove.Channel(topic, schema=schema, message_encoding="json", context=context)


class SubprotocolRelay:
    """A WebSocket server on (host, port) that accepts ``SUBPROTOCOLS`` and relays to the SDK server.

    Each client connection gets its own connection to ``upstream`` (``ws://127.0.0.1:<sdk port>``, subprotocol
    ``foxglove.sdk.v1``); every frame is passed unchanged, text as text and binary as binary, both ways. When
    either side closes, both are closed. A client offering neither subprotocol gets HTTP 400, as from the SDK.
    """

    def __init__(self, host: str, port: int, upstream: str) -> None:
        from websockets.sync.server import serve

        self._upstream = upstream
        self._server = serve(
            self._relay,
            host,
            port,
            subprotocols=list(SUBPROTOCOLS),  # type: ignore[arg-type]
            compression=None,  # as the SDK server: frames are passed as they come
            max_size=MAX_CLIENT_MESSAGE,
        )
        self._thread = threading.Thread(target=self._server.serve_forever, name="fsd-view-ws", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return int(self._server.socket.getsockname()[1])

    def _relay(self, client: Any) -> None:
        from websockets.exceptions import WebSocketException
        from websockets.sync.client import connect

        try:
            with connect(
                self._upstream,
                subprotocols=[SDK_SUBPROTOCOL],  # type: ignore[list-item]
                compression=None,
                max_size=None,  # clouds are larger than websockets' 1 MiB default
                max_queue=RELAY_QUEUE,
                open_timeout=5.0,
                ping_interval=None,  # loopback
            ) as upstream:
                back = threading.Thread(
                    target=_pump, args=(client, upstream), name="fsd-view-ws-in", daemon=True
                )
                back.start()
                _pump(upstream, client)
                back.join(10.0)
        except (OSError, TimeoutError, WebSocketException) as exc:
            client.close(1011, f"Foxglove server unavailable: {type(exc).__name__}")

    def close(self) -> None:
        """Stop accepting, close every client connection and wait (bounded) for the relay threads."""
        done = threading.Thread(target=self._server.shutdown, daemon=True)
        done.start()
        done.join(10.0)
        self._thread.join(5.0)


def _pump(source: Any, sink: Any) -> None:
    """Send every frame of source to sink until either closes; then close both."""
    from websockets.exceptions import ConnectionClosed

    try:
        for frame in source:
            sink.send(frame)
    except ConnectionClosed:
        pass
    finally:
        source.close()
        sink.close()


class LiveView:
    """The bus, shown in Foxglove: subscribers + a dispatcher thread + a WebSocket server (+ MCAP).

    session: an open zenoh session (left open by ``close``). port 0 picks a free one (``self.port``). The
    WebSocket on (host, port) is the relay (either subprotocol); the SDK server itself listens on a free
    loopback port (``self.sdk_port``, subprotocol ``foxglove.sdk.v1`` only).
    """

    def __init__(
        self,
        session: zenoh.Session,
        *,
        port: int = 8765,
        host: str = "127.0.0.1",
        record: Path | None = None,
        keys: ViewKeys = ViewKeys(),
        limits: CodecLimits = CodecLimits(),
        max_queue: int = 256,
    ) -> None:
        import foxglove

        self.keys = keys
        self.stats = ViewStats()
        self._session = session
        self._limits = limits
        self._cond = threading.Condition()
        # (kind, sensor or key) -> (key, payload), kind "clouds" or "ros2_clouds": latest wins per source
        self._clouds: dict[tuple[str, str], tuple[str, bytes]] = {}
        self._small: collections.deque[tuple[str, bytes]] = collections.deque(maxlen=max_queue)
        self._closed = False
        self._context = foxglove.Context()
        self._channels: dict[str, Any] = {}  # topic -> channel (dispatcher thread only)
        self._mcap = None
        if record is not None:
            try:
                self._mcap = foxglove.open_mcap(record, context=self._context)
            except Exception as exc:  # noqa: BLE001 - the SDK raises its own error type
                raise StartupError(f"cannot record to {record}: {exc}") from None
        try:
            self._server = foxglove.start_server(
                name="fsd-service view", host="127.0.0.1", port=0, context=self._context
            )
        except Exception as exc:  # noqa: BLE001 - the SDK raises its own error type
            if self._mcap is not None:
                self._mcap.close()
            raise StartupError(f"cannot start the Foxglove server: {exc}") from None
        try:
            self._relay = SubprotocolRelay(host, port, f"ws://127.0.0.1:{self.sdk_port}")
        except OSError as exc:  # e.g. the port is taken
            self._server.stop()
            if self._mcap is not None:
                self._mcap.close()
            raise StartupError(f"cannot serve Foxglove on {host}:{port}: {exc}") from None
        self._health = _json_channel("/fsd/health", HealthV1, self._context)
        self._latency = _json_channel("/fsd/latency", LatencyV1, self._context)
        self._thread = threading.Thread(target=self._dispatch, name="fsd-view", daemon=True)
        self._thread.start()
        self._subs = [
            session.declare_subscriber(keys.clouds, self._on_cloud),
            session.declare_subscriber(keys.detections, self._on_small("detections")),
            session.declare_subscriber(keys.health, self._on_small("health")),
            session.declare_subscriber(keys.latency, self._on_small("latency")),
        ]
        if keys.ros2_clouds is not None:
            self._subs.append(session.declare_subscriber(keys.ros2_clouds, self._on_ros_cloud))

    @property
    def port(self) -> int:
        """The public WebSocket port (either subprotocol)."""
        return self._relay.port

    @property
    def sdk_port(self) -> int:
        """The SDK server's own loopback port (``foxglove.sdk.v1`` only)."""
        return int(self._server.port)

    # ------------------------------------------------------------------ zenoh threads: store and notify
    def _on_cloud(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        self._latest("clouds", sensor_from_key(self.keys.clouds, key), key, sample.payload.to_bytes())

    def _on_ros_cloud(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)  # one rmw_zenoh publisher key per topic and type hash
        self._latest("ros2_clouds", key, key, sample.payload.to_bytes())

    def _latest(self, kind: str, source: str, key: str, payload: bytes) -> None:
        with self._cond:
            self.stats.received[kind] += 1
            if self._clouds.pop((kind, source), None) is not None:
                self.stats.replaced += 1
            self._clouds[(kind, source)] = (key, payload)
            self._cond.notify()

    def _on_small(self, kind: str) -> Callable[[zenoh.Sample], None]:
        def callback(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            with self._cond:
                self.stats.received[kind] += 1
                if len(self._small) == self._small.maxlen:
                    self.stats.overflow += 1
                self._small.append((kind, payload))
                self._cond.notify()

        return callback

    # -------------------------------------------------------------------------------- dispatcher thread
    def _dispatch(self) -> None:
        while True:
            with self._cond:
                while not (self._clouds or self._small or self._closed):
                    self._cond.wait()
                if self._closed and not (self._clouds or self._small):
                    return  # what arrived before close is still shown (and recorded)
                clouds = list(self._clouds.items())
                self._clouds.clear()
                small = list(self._small)
                self._small.clear()
            for (kind, source), (key, payload) in clouds:
                if kind == "clouds":
                    self._show_cloud(source, key, payload)
                else:
                    self._show_ros_cloud(key, payload)
            for kind, payload in small:
                self._show_small(kind, payload)

    def _invalid(self, what: str) -> None:
        with self._cond:
            self.stats.invalid += 1
            self.stats.last_invalid = what

    def _channel(self, topic: str, make: Callable[..., Any]) -> Any:
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._channels[topic] = make(topic, context=self._context)
        return channel

    def _show_cloud(self, sensor: str, key: str, payload: bytes) -> None:
        from foxglove.channels import PointCloudChannel

        try:
            cloud = decode_cloud(payload, self._limits, sensor_id=sensor)
        except CloudRejected as exc:
            self._invalid(f"{key}: {exc}")
            return
        msg = cloud.msg
        points = (
            msg.points if len(cloud.points) == msg.num_points else cloud.points.tobytes()
        )  # NaN rows dropped
        self._channel(cloud_topic(sensor), PointCloudChannel).log(
            point_cloud(msg.fields, points, msg.frame_id, msg.stamp_ns)
        )
        with self._cond:
            self.stats.shown["clouds"] += 1

    def _show_ros_cloud(self, key: str, payload: bytes) -> None:
        """A CDR PointCloud2 on an rmw_zenoh key: x, y, z, intensity float32 on the channel named by its topic."""
        import numpy as np
        from foxglove.channels import PointCloudChannel

        from service.ros2 import decode_pointcloud2, parse_key

        try:
            topic = parse_key(key).topic
            cloud = decode_pointcloud2(payload, self._limits)
        except ValueError as exc:  # CloudRejected is one; parse_key raises it for a foreign key
            self._invalid(f"{key}: {exc}")
            return
        points = np.ascontiguousarray(cloud.points, dtype="<f4").tobytes()
        self._channel(topic, PointCloudChannel).log(
            point_cloud(("x", "y", "z", "intensity"), points, cloud.frame_id, cloud.stamp_ns)
        )
        with self._cond:
            self.stats.shown["ros2_clouds"] += 1

    def _show_small(self, kind: str, payload: bytes) -> None:
        from foxglove.channels import SceneUpdateChannel

        models: dict[str, type[BaseModel]] = {
            "detections": DetectionsV1,
            "health": HealthV1,
            "latency": LatencyV1,
        }
        model = models[kind]
        try:
            msg = model.model_validate_json(payload)
        except Exception as exc:  # noqa: BLE001 - a foreign message on our keys: count it, go on
            self._invalid(f"{kind}: {str(exc).splitlines()[0]}")
            return
        if isinstance(msg, DetectionsV1):
            self._channel(boxes_topic(msg.sensor_id), SceneUpdateChannel).log(scene_update(msg))
        elif kind == "health":
            self._health.log(payload)
        else:
            self._latency.log(payload)
        with self._cond:
            self.stats.shown[kind] += 1

    # ------------------------------------------------------------------------------------------ closing
    def close(self) -> None:
        """Stop listening, finish the dispatcher, stop the server and finish the MCAP file."""
        if self._closed:
            return
        for sub in self._subs:
            sub.undeclare()
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join(5.0)
        self._server.stop()  # closes the relay's upstream connections, so their clients too
        self._relay.close()
        if self._mcap is not None:
            self._mcap.close()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


#: How long a view in the default client mode waits for the bus at start (the worker may still be loading),
#: in tries of CONNECT_TRY_MS each (so SIGINT / SIGTERM stop the wait within about a try).
CONNECT_WAIT_S = 60.0
CONNECT_TRY_MS = 1000


def view_session_settings(settings: ClientSettings) -> tuple[ClientSettings, dict[str, Any]]:
    """The view's bus settings and extra zenoh config keys: a zenoh client unless a mode was chosen.

    A peer does not forward between two other peers (and gossip scouting is off with multicast), so a view that
    joined ``fsd-service run`` as a peer beside a peer publisher would get the worker's own outputs and no
    cloud. A client of the worker (or of a router) gets every publisher's samples routed to it. Without
    ``--mode`` / ``FSD_CLIENT_MODE`` or a zenoh config file, the view is a client whose open tries for
    CONNECT_TRY_MS (run_view retries for CONNECT_WAIT_S: the README starts the worker, the publisher and the
    view together, and the worker may not listen yet).
    """
    if "mode" in settings.model_fields_set or settings.zenoh_config is not None:
        return settings, {}
    client = settings.model_copy(update={"mode": "client"})
    return client, {"connect/timeout_ms": CONNECT_TRY_MS}


def _open_waiting(
    settings: ClientSettings, extra: dict[str, Any], stop: threading.Event, out: TextIO
) -> zenoh.Session | None:
    """open_session; with extra (the default client), retried for CONNECT_WAIT_S. None: stopped meanwhile."""
    if not extra:
        return open_session(settings)
    deadline = time.monotonic() + CONNECT_WAIT_S
    said = False
    while True:
        try:
            return open_session(settings, extra)
        except StartupError:
            if time.monotonic() > deadline:
                raise
        if not said:
            print(
                f"fsd-service view: waiting up to {CONNECT_WAIT_S:.0f} s for {list(settings.connect)} "
                "(is `fsd-service run` or a router up?)",
                file=out,
                flush=True,
            )
            said = True
        if stop.wait(0.2):
            return None


def run_view(
    settings: ClientSettings,
    port: int = 8765,
    host: str = "127.0.0.1",
    record: Path | None = None,
    duration_s: float = 0.0,
    out: TextIO = sys.stderr,
    ros2_domain: int | None = None,
) -> int:
    """``fsd-service view``: serve the live view until SIGINT / SIGTERM (or ``duration_s`` > 0 passes).

    ros2_domain: the ROS domain whose PointCloud2 topics are shown (None: ``ROS_DOMAIN_ID``, else 0).
    """
    import os

    from service.tools import _stop_on_signals

    if record is not None and record.exists():
        raise StartupError(f"{record} exists; pick another --record file (it is never overwritten)")
    if ros2_domain is None:
        text = os.environ.get("ROS_DOMAIN_ID", "").strip()
        try:
            ros2_domain = int(text) if text else 0
        except ValueError:
            raise StartupError(f"ROS_DOMAIN_ID={text!r} is not an integer in [0, 232]") from None
    keys = ViewKeys(ros2_clouds=ros2_cloud_key(ros2_domain))
    settings, extra = view_session_settings(settings)
    stop = threading.Event()
    _stop_on_signals(stop)
    opened = _open_waiting(settings, extra, stop, out)
    if opened is None:
        print("fsd-service view: stopped before the bus answered", file=out, flush=True)
        return 0
    with (
        opened as session,
        LiveView(session, port=port, host=host, record=record, keys=keys) as view,
    ):
        where = f"ws://{host}:{view.port}"
        saved = f"; recording to {record}" if record is not None else ""
        print(
            f"fsd-service view: Foxglove live view on {where} (open it in Foxglove: Open connection, "
            f"Foxglove WebSocket; subprotocol {' or '.join(SUBPROTOCOLS)}); zenoh {settings.mode} of "
            f"{list(settings.connect)}; ROS 2 PointCloud2 of domain {ros2_domain}{saved}",
            file=out,
            flush=True,
        )
        deadline = time.monotonic() + duration_s if duration_s > 0 else math.inf
        while not stop.wait(0.2) and time.monotonic() < deadline:
            pass
        s = view.stats
    shown = ", ".join(
        f"{k.replace('_', ' ').replace('ros2', 'ROS 2')} {s.shown[k]}/{s.received[k]}"
        for k in ("clouds", "ros2_clouds", "detections", "health", "latency")
    )
    print(
        f"fsd-service view: shown/received {shown}; clouds replaced by newer {s.replaced}, "
        f"queue overflow {s.overflow}, invalid {s.invalid}"
        + (f" ({s.last_invalid})" if s.last_invalid else ""),
        file=out,
        flush=True,
    )
    return 0
