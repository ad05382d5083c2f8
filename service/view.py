"""Live view: the bus's clouds, boxes, health and latency as a Foxglove WebSocket server (and MCAP file).

``fsd-service view`` joins the bus like the other tools and serves, with the ``foxglove-sdk`` package
(WebSocket subprotocol ``foxglove.sdk.v1``):

- ``/lidar/<sensor>/points``: ``foxglove.PointCloud`` of every cloud on ``lidar/*/points``, in the sensor's
  own frame (``frame_id`` of the cloud), every column as a float32 field (the wire bytes are passed as is:
  PointCloudV1 points are little-endian float32 rows, which is Foxglove's packed layout);
- ``/fsd/detections/<sensor>``: ``foxglove.SceneUpdate`` per DetectionsV1: it deletes the previous boxes
  and adds one entity per box (a cube coloured by class, a text ``<class> <score>`` above it), in the
  frame the boxes came in (the cloud's ``frame_id``), so clouds and boxes overlay without transforms;
- ``/fsd/health`` and ``/fsd/latency``: the HealthV1 / LatencyV1 JSON as published, with their JSON Schemas.

Channels of a sensor are created (and advertised) when its first message arrives. ``record`` writes the
same channels to an MCAP file (``foxglove.open_mcap`` on the same context).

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


class LiveView:
    """The bus, shown in Foxglove: subscribers + a dispatcher thread + a WebSocket server (+ MCAP).

    session: an open zenoh session (left open by ``close``). port 0 picks a free one (``self.port``).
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
        self._clouds: dict[str, tuple[str, bytes]] = {}  # sensor -> (key, payload): latest wins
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
                name="fsd-service view", host=host, port=port, context=self._context
            )
        except Exception as exc:  # noqa: BLE001 - e.g. the port is taken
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

    @property
    def port(self) -> int:
        return int(self._server.port)

    # ------------------------------------------------------------------ zenoh threads: store and notify
    def _on_cloud(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        with self._cond:
            self.stats.received["clouds"] += 1
            sensor = sensor_from_key(self.keys.clouds, key)
            if self._clouds.pop(sensor, None) is not None:
                self.stats.replaced += 1
            self._clouds[sensor] = (key, payload)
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
            for sensor, (key, payload) in clouds:
                self._show_cloud(sensor, key, payload)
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
        self._server.stop()
        if self._mcap is not None:
            self._mcap.close()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run_view(
    settings: ClientSettings,
    port: int = 8765,
    host: str = "127.0.0.1",
    record: Path | None = None,
    duration_s: float = 0.0,
    out: TextIO = sys.stderr,
) -> int:
    """``fsd-service view``: serve the live view until SIGINT / SIGTERM (or ``duration_s`` > 0 passes)."""
    from service.tools import _stop_on_signals

    if record is not None and record.exists():
        raise StartupError(f"{record} exists; pick another --record file (it is never overwritten)")
    stop = threading.Event()
    _stop_on_signals(stop)
    with open_session(settings) as session, LiveView(session, port=port, host=host, record=record) as view:
        where = f"ws://{host}:{view.port}"
        saved = f"; recording to {record}" if record is not None else ""
        print(
            f"fsd-service view: Foxglove live view on {where} (open it in Foxglove: Open connection, "
            f"Foxglove WebSocket){saved}",
            file=out,
            flush=True,
        )
        deadline = time.monotonic() + duration_s if duration_s > 0 else math.inf
        while not stop.wait(0.2) and time.monotonic() < deadline:
            pass
        s = view.stats
    shown = ", ".join(
        f"{k} {s.shown[k]}/{s.received[k]}" for k in ("clouds", "detections", "health", "latency")
    )
    print(
        f"fsd-service view: shown/received {shown}; clouds replaced by newer {s.replaced}, "
        f"queue overflow {s.overflow}, invalid {s.invalid}"
        + (f" ({s.last_invalid})" if s.last_invalid else ""),
        file=out,
        flush=True,
    )
    return 0
