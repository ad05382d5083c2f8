"""What a worker publishes: the outbox thread (errors, health, health replies) and the detection publisher.

The outbox thread takes work from one queue: ErrorV1s queued by the intake callbacks (service.intake),
health requests, and health queries handed over by the queryable callback; it publishes health every period
too. Detections and latency are published by ``ResultPublisher`` on the predictor thread itself (no hand-off
to another thread: one less wake-up per frame), with the ROS 2 outputs of a ROS 2 input (service.ros2_node).
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import zenoh

from schemas import DetectionsV1, ErrorV1, HealthV1, LatencyV1, PointCloudV1
from service.health import Monitor
from service.log import WorkerLog
from service.ros2_node import RosNode
from service.transport import JSON

if TYPE_CHECKING:
    from service.intake import Inbound
    from service.settings import WorkerSettings

ERROR_OUTBOX = 256  # queued ErrorV1 beyond this are counted, not published (a flood must not grow memory)


def small_qos() -> dict:
    """Publisher options of every small output (detections, latency, health, errors)."""
    return {
        "encoding": JSON,
        # BLOCK, not DROP: under CPU starvation DROP lost small outputs here (its 1 ms wait_before_drop);
        # outputs are small and published from the outbox thread, so a slow consumer never stalls the model.
        "congestion_control": zenoh.CongestionControl.BLOCK,
        "priority": zenoh.Priority.REAL_TIME,
        "express": True,
    }


class Outbox:
    """The outbox thread's queue and loop: ``run`` until ``stop``; ``declare`` its publishers before ``run``.

    health() builds the HealthV1 to publish; on_overflow runs (under the outbox's lock) for every ErrorV1
    refused because ERROR_OUTBOX of them are already waiting.
    """

    def __init__(
        self,
        health: Callable[[], HealthV1],
        query_key: str,
        period_s: float,
        on_overflow: Callable[[], None],
    ):
        self.queue: queue.Queue = queue.Queue()
        self.query_key = query_key
        self._health = health
        self._period_s = period_s
        self._on_overflow = on_overflow
        self._errors_pending = 0
        self._errors_lock = threading.Lock()
        self._open = False  # publishers declared and the session not closed yet: health may be published
        self._pub_health: zenoh.Publisher | None = None
        self._pub_err: zenoh.Publisher | None = None
        self._queryable: zenoh.Queryable | None = None

    def declare(self, session: zenoh.Session, health_key: str, errors_key: str) -> None:
        """Declare the health and error publishers and the health queryable on session."""
        self._pub_health = session.declare_publisher(health_key, **small_qos())
        self._pub_err = session.declare_publisher(errors_key, **small_qos())
        self._queryable = session.declare_queryable(self.query_key, self.on_query)
        self._open = True

    def close(self) -> None:
        """Undeclare the queryable; health is no longer published (the session is about to close)."""
        if self._queryable is not None:
            self._queryable.undeclare()
            self._queryable = None
        self._open = False

    # ------------------------------------------------------------------------ any thread (never blocks)
    def queue_error(self, err: ErrorV1) -> None:
        """Queue an ErrorV1 for publication, or count it (on_overflow) when the outbox is full."""
        with self._errors_lock:
            if self._errors_pending >= ERROR_OUTBOX:
                self._on_overflow()
                return
            self._errors_pending += 1
        self.queue.put(("error", err))

    def request_health(self) -> None:
        """Publish health soon (a state, model or membership change)."""
        self.queue.put(("health", None))

    def on_query(self, query: zenoh.Query) -> None:
        """Queryable callback: hand the query to the outbox thread, which replies."""
        self.queue.put(("query", query))

    def stop(self) -> None:
        """Make ``run`` return once the work queued before is done."""
        self.queue.put(("stop", None))

    # ------------------------------------------------------------------------------------ outbox thread
    def run(self) -> None:
        period = self._period_s
        next_health = time.monotonic()
        while True:
            timeout = max(0.0, next_health - time.monotonic())
            try:
                kind, item = self.queue.get(timeout=timeout)
            except queue.Empty:
                kind, item = "tick", None
            if kind == "stop":
                return
            if kind == "error":
                with self._errors_lock:
                    self._errors_pending -= 1
                self._error_publisher().put(item.model_dump_json())
            elif kind == "query":
                self._reply_health(item)
            elif kind == "health":
                self.publish_health()
            if time.monotonic() >= next_health:
                self.publish_health()
                next_health = time.monotonic() + period

    def publish_health(self) -> None:
        """Publish health now (the outbox thread, or the main thread once the outbox thread has stopped)."""
        if self._open and self._pub_health is not None:
            self._pub_health.put(self._health().model_dump_json())

    def _error_publisher(self) -> zenoh.Publisher:
        if self._pub_err is None:  # never: run() starts after declare()
            raise RuntimeError("the outbox publishes an error before its publishers were declared")
        return self._pub_err

    def _reply_health(self, query: zenoh.Query) -> None:
        try:
            query.reply(self.query_key, self._health().model_dump_json(), encoding=JSON)
        finally:
            query.drop()


@dataclass(frozen=True)
class Result:
    """Detections of one cloud ready to publish."""

    sensor_id: str
    inbound: Inbound
    message: DetectionsV1


class ResultPublisher:
    """Publishes each cloud's DetectionsV1 and LatencyV1 (and, for a ROS 2 input, its ROS 2 outputs).

    Called on the predictor thread; ``declare`` the publishers first. ``ros`` is the worker's ROS 2 node,
    set once the session is open (None without ROS 2).
    """

    def __init__(self, settings: WorkerSettings, monitor: Monitor, log: WorkerLog):
        self._worker_id = settings.worker_id
        self._detections_key = settings.detections_key
        self._latency_key = settings.latency_key
        self._monitor = monitor
        self._log = log
        self.ros: RosNode | None = None
        self._pub_det: zenoh.Publisher | None = None
        self._pub_lat: zenoh.Publisher | None = None

    def declare(self, session: zenoh.Session) -> None:
        self._pub_det = session.declare_publisher(self._detections_key, **small_qos())
        self._pub_lat = session.declare_publisher(self._latency_key, **small_qos())

    def set_model(self, detector: Any) -> None:
        """The loaded model (its classes and heading decide the ROS 2 outputs' fields)."""
        if self.ros is not None:
            self.ros.set_model(detector)

    def publish(self, result: Result) -> None:
        if self._pub_det is None or self._pub_lat is None:  # never: the predictor loop starts after declare()
            raise RuntimeError("detections published before the publishers were declared")
        t0 = time.monotonic_ns()
        msg = result.message
        self._pub_det.put(msg.model_dump_json())
        if result.inbound.ros:
            self._publish_ros(msg)
        t1 = time.monotonic_ns()
        header: PointCloudV1 = result.inbound.cloud.msg
        self._monitor.processed(result.sensor_id, header.seq, header.stamp_ns)
        latency = LatencyV1(
            worker_id=self._worker_id,
            sensor_id=header.sensor_id,
            seq=header.seq,
            stamp_ns=header.stamp_ns,
            decode_ms=msg.timing.decode_ms,
            queue_ms=msg.timing.queue_ms,
            batch_size=msg.timing.batch_size,
            infer_ms=msg.timing.infer_ms,
            publish_ms=(t1 - t0) / 1e6,
            service_ms=(t1 - result.inbound.received_ns) / 1e6,
            age_ms=(time.time_ns() - header.stamp_ns) / 1e6,
        )
        self._pub_lat.put(latency.model_dump_json())

    def _publish_ros(self, msg: DetectionsV1) -> None:
        """The ROS 2 outputs of one ROS 2 input (the DetectionsV1's boxes, same order), rmw attachment on."""
        if self.ros is None:
            return
        try:
            self.ros.publish(msg)
        except ValueError as exc:  # e.g. a stamp past 2038 (int32 seconds): DetectionsV1 is out already
            self._log.once(
                f"ros-encode:{msg.sensor_id}",
                f"fsd-service: warning: no ROS 2 detections for sensor {msg.sensor_id!r}: {exc}",
            )
