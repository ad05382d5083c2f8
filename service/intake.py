"""Cloud intake: the zenoh subscriber callbacks that admit, decode and queue clouds, and rejection.

One intake per transport: ``CloudIntake`` takes the pipeline's PointCloudV1 from the worker's input key,
``RosIntake`` takes CDR sensor_msgs/msg/PointCloud2 from each ROS 2 topic's rmw_zenoh key (service.ros2).
Both run on zenoh's subscriber threads (docs/ARCHITECTURE.md §4.1: zenoh is an edge): skip (undecoded,
counted ``not_owned``) a cloud of a sensor another worker owns (service.membership), else copy the payload,
decode and validate it (bounded, no zenoh calls, no waiting), then put it in the per-sensor latest-wins
inbox (service.inbox) or reject it: ``Rejections`` queues its ErrorV1 on the outbox and counts it.

Every message ends in exactly one of processed / dropped / rejected / not_owned: the counters move only as
the last step of each path, and when handling raises (a bug, or an ErrorV1 that cannot be built from the
message's values) nothing has been counted yet, so the last resort counts it as rejected with a minimal
ErrorV1.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import zenoh

from schemas import ErrorV1
from service.codec import CloudRejected, DecodedCloud, decode_cloud
from service.health import Monitor
from service.inbox import LatestInbox
from service.log import WorkerLog
from service.membership import Ownership
from service.ros2 import decode_attachment, decode_pointcloud2, decoded_cloud, subscription_key
from service.settings import WorkerSettings
from service.transport import sensor_from_key


@dataclass(frozen=True)
class Inbound:
    """A decoded cloud waiting for the model; times are time.monotonic_ns()."""

    key: str
    cloud: DecodedCloud
    received_ns: int
    decode_ms: float
    ros: bool = False  # a ROS 2 PointCloud2: its detections also go out as a Detection3DArray


class Rejections:
    """A refused cloud's ErrorV1 queued for publication (queue_error) and counted rejected (service.health)."""

    def __init__(
        self,
        settings: WorkerSettings,
        monitor: Monitor,
        queue_error: Callable[[ErrorV1], None],
        log: WorkerLog,
    ):
        self.settings = settings
        self.monitor = monitor
        self.queue_error = queue_error
        self._log = log

    def reject(self, key: str, sensor_id: str, err: ErrorV1, in_flight: bool = False) -> None:
        self.queue_error(err)
        self.monitor.rejected(sensor_id, key, err, in_flight=in_flight)  # last: see the module docstring

    def refuse(self, key: str, sensor_id: str, exc: CloudRejected) -> None:
        """A cloud the codec refused: its ErrorV1 queued and counted rejected (or the last resort)."""
        try:
            err = exc.to_error(key, self.settings.worker_id, sensor_id)
        except Exception as build_exc:  # e.g. a header value that does not fit ErrorV1
            self.last_resort(key, sensor_id, build_exc, exc)
            return
        self.reject(key, sensor_id, err)

    def reject_unknown(self, key: str, sensor_id: str) -> None:
        """A cloud of a new sensor beyond max_sensors: an ErrorV1, but no counters (memory stays bounded)."""
        err = ErrorV1(
            worker_id=self.settings.worker_id,
            stamp_ns=time.time_ns(),
            key=key,
            sensor_id=sensor_id,
            code="sensor",
            field="sensor_id",
            limit=f"at most {self.settings.max_sensors} sensors per worker (max_sensors)",
            reason=f"sensor {sensor_id!r} would exceed the sensor limit; not counted",
        )
        self.queue_error(err)

    def last_resort(
        self, key: str, sensor_id: str, exc: Exception, rejection: CloudRejected | None = None
    ) -> None:
        """Count a message whose handling failed as rejected, with the most ErrorV1 that can still be built.

        exc is what failed; rejection, when known, is the refusal whose ErrorV1 could not be built.
        """
        if self.monitor.num_sensors() >= self.settings.max_sensors and not self.monitor.has_sensor(sensor_id):
            self.monitor.errors_not_published += 1  # never counted: the sensor limit keeps memory bounded
            return
        what = f"{type(exc).__name__}: {exc}"[:500]
        err: ErrorV1 | None = None
        try:
            err = ErrorV1(
                worker_id=self.settings.worker_id,
                stamp_ns=time.time_ns(),
                key=key,
                sensor_id=sensor_id,
                code="schema" if rejection is None else rejection.code,
                field=None if rejection is None else rejection.field,
                limit=None if rejection is None else rejection.limit,
                reason=("message refused" if rejection is None else str(rejection.reason)[:500])
                + f"; the detailed error could not be built ({what})",
            )
        except Exception:  # even the minimal error failed: count it, publish nothing
            self.monitor.errors_not_published += 1
        self.monitor.rejected(sensor_id, key, err)
        if err is not None:
            self.queue_error(err)
        self._log.once(
            "last-resort", f"fsd-service: a message on {key!r} was refused by the last resort: {what}"
        )


class _Intake:
    """What both intakes share: admission (sensor limit, ownership) and the hand-off to the inbox."""

    def __init__(
        self,
        settings: WorkerSettings,
        monitor: Monitor,
        ownership: Ownership,
        inbox: LatestInbox[Inbound],
        rejections: Rejections,
    ):
        self.settings = settings
        self.monitor = monitor
        self.ownership = ownership
        self.inbox = inbox
        self.rejections = rejections
        self._limits = settings.codec_limits()

    def _admit(self, key: str, sensor_id: str) -> bool:
        """Whether a cloud of sensor_id is decoded at all: within the sensor limit and owned by this worker."""
        if self.monitor.num_sensors() >= self.settings.max_sensors and not self.monitor.has_sensor(sensor_id):
            self.rejections.reject_unknown(key, sensor_id)
            return False
        if not self.ownership.owns(sensor_id):  # before decoding: another worker serves this sensor
            self.monitor.not_owned(sensor_id, key)
            return False
        return True

    def _enqueue(self, sensor_id: str, inbound: Inbound) -> None:
        key = inbound.key
        self.inbox.put(sensor_id, inbound, lambda d: self.monitor.queued(sensor_id, key, d is not None))


class CloudIntake(_Intake):
    """PointCloudV1 (msgpack, service.codec) from the worker's input key, one zenoh subscriber."""

    _subscriber: zenoh.Subscriber | None = None

    def declare(self, session: zenoh.Session) -> None:
        self._subscriber = session.declare_subscriber(self.settings.input_key, self.on_cloud)

    def undeclare(self) -> None:
        if self._subscriber is not None:
            self._subscriber.undeclare()
        self._subscriber = None

    def on_cloud(self, sample: zenoh.Sample) -> None:
        """Subscriber callback: decode, validate, enqueue. Never blocks, never calls zenoh."""
        key = str(sample.key_expr)
        sensor_id = sensor_from_key(self.settings.input_key, key)
        try:
            self._handle(sample, key, sensor_id)
        except Exception as exc:
            self.rejections.last_resort(key, sensor_id, exc)

    def _handle(self, sample: zenoh.Sample, key: str, sensor_id: str) -> None:
        """The counters move only as the last step of each path (so the last resort never counts twice)."""
        t0 = time.monotonic_ns()
        if not self._admit(key, sensor_id):
            return
        try:
            cloud = decode_cloud(sample.payload.to_bytes(), self._limits, sensor_id)
        except CloudRejected as exc:
            self.rejections.refuse(key, sensor_id, exc)
            return
        self._enqueue(sensor_id, Inbound(key, cloud, t0, (time.monotonic_ns() - t0) / 1e6))


class RosIntake(_Intake):
    """CDR sensor_msgs/msg/PointCloud2 from each ROS 2 topic (``ros2_topics``): one subscriber per topic."""

    def __init__(
        self,
        settings: WorkerSettings,
        monitor: Monitor,
        ownership: Ownership,
        inbox: LatestInbox[Inbound],
        rejections: Rejections,
    ):
        super().__init__(settings, monitor, ownership, inbox, rejections)
        self.sensors = settings.ros2_sensors()  # topic -> sensor id
        self._subscribers: list[zenoh.Subscriber] = []
        self._in_seq: dict[str, int] = {}  # per ROS sensor, for clouds without an rmw attachment

    def declare(self, session: zenoh.Session) -> None:
        for topic, sensor_id in self.sensors.items():
            key = subscription_key(topic, domain=self.settings.ros2_domain)
            self._subscribers.append(
                session.declare_subscriber(key, partial(self.on_cloud, sensor_id=sensor_id))
            )

    def undeclare(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self._subscribers = []

    def on_cloud(self, sample: zenoh.Sample, sensor_id: str) -> None:
        """Subscriber callback of one ROS 2 topic: as CloudIntake.on_cloud, for CDR PointCloud2."""
        key = str(sample.key_expr)
        try:
            self._handle(sample, key, sensor_id)
        except Exception as exc:
            self.rejections.last_resort(key, sensor_id, exc)

    def _handle(self, sample: zenoh.Sample, key: str, sensor_id: str) -> None:
        """Decode a PointCloud2 into the pipeline's DecodedCloud (header frame_id and stamp kept); counters last.

        seq is rmw_zenoh's attachment sequence number when the sample carries one, else this worker's count
        of the topic's messages (from 0).
        """
        t0 = time.monotonic_ns()
        if not self._admit(key, sensor_id):
            return
        # one subscriber (one callback thread) per topic and sensor: this counter has a single writer
        count = self._in_seq.get(sensor_id, 0)
        self._in_seq[sensor_id] = count + 1
        raw = sample.attachment
        attachment = decode_attachment(None if raw is None else raw.to_bytes())
        seq = count if attachment is None or attachment.sequence_number < 0 else attachment.sequence_number
        try:
            cloud = decoded_cloud(decode_pointcloud2(sample.payload.to_bytes(), self._limits), sensor_id, seq)
        except CloudRejected as exc:
            exc.seq = seq
            self.rejections.refuse(key, sensor_id, exc)
            return
        self._enqueue(sensor_id, Inbound(key, cloud, t0, (time.monotonic_ns() - t0) / 1e6, ros=True))
