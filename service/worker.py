"""Detection worker: zenoh clouds in, micro-batched FSD inference, detections / latency / health / errors out.

Threads (docs/ARCHITECTURE.md §4.1: zenoh is an edge):

- zenoh's subscriber thread runs ``_on_cloud``: skip (undecoded, counted ``not_owned``) a cloud of a
  sensor another worker owns (service.membership), else copy the payload, decode and validate it (bounded,
  no zenoh calls, no waiting), then put it in the per-sensor latest-wins inbox or queue an ErrorV1.
  Each ROS 2 topic (``ros2_topics``) has its own subscriber on rmw_zenoh's key, whose thread runs
  ``_on_ros_cloud``: the same steps with the CDR PointCloud2 decoder (service.ros2).
- zenoh's liveliness subscriber thread updates the live member set of the dynamic pool (never blocks).
- the predictor thread loads and warms up the model, then loops: collect a micro-batch, infer, publish
  each cloud's DetectionsV1 and LatencyV1 (no hand-off to another thread: one less wake-up per frame),
  and for a ROS 2 input also a vision_msgs/msg/Detection3DArray on the ROS output topic (and an Autoware
  DetectedObjects with ``ros2_autoware_topic``): service.ros2_node holds these and the node's graph tokens.
- the outbox thread publishes errors (queued by the subscriber callback), health every period, and
  replies to health queries (queued by the queryable callback) on the concrete key.
- the main thread opens the session, waits for a signal and runs the lifecycle
  starting -> ready -> draining -> stopped.
"""

from __future__ import annotations

import hashlib
import os
import queue
import signal
import sys
import threading
import time
from dataclasses import dataclass
from functools import partial
from typing import TextIO

import zenoh

from schemas import DetectionsV1, ErrorV1, FrameTimingV1, LatencyV1, PointCloudV1
from service.codec import CloudRejected, DecodedCloud, decode_cloud
from service.convert import detections_message, model_info, mount_message
from service.health import Monitor
from service.inbox import LatestInbox, collect_batch
from service.membership import Membership, Ownership, StaticOwnership, worker_from_key
from service.memory import HeapTrimmer
from service.mount import SensorMount, SensorMounts
from service.predictor import IDENTITY, Predictor, SensorTransform, load_predictor, model_points
from service.ros2 import decode_attachment, decode_pointcloud2, decoded_cloud, subscription_key
from service.ros2_node import RosNode
from service.settings import StartupError, WorkerSettings
from service.transport import JSON, open_session, sensor_from_key

_SHARDING_KEY = "fsd/sharding"  # liveliness: fsd/sharding/<input key hash>/<static|dynamic>/<worker_id>
_ERROR_OUTBOX = 256  # queued ErrorV1 beyond this are counted, not published (a flood must not grow memory)


@dataclass(frozen=True)
class _Inbound:
    """A decoded cloud waiting for the model; times are time.monotonic_ns()."""

    key: str
    cloud: DecodedCloud
    received_ns: int
    decode_ms: float
    ros: bool = False  # a ROS 2 PointCloud2: its detections also go out as a Detection3DArray


@dataclass(frozen=True)
class _Result:
    """Detections of one cloud ready to publish."""

    sensor_id: str
    inbound: _Inbound
    message: DetectionsV1


class Worker:
    """One detection worker on one zenoh session; ``start`` then ``stop``, or ``run`` for the whole life."""

    def __init__(
        self, settings: WorkerSettings, predictor: Predictor | None = None, log: TextIO | None = None
    ):
        self.settings = settings
        self._log = sys.stderr if log is None else log
        self._logged: set[str] = set()
        self.monitor = Monitor(
            settings.worker_id,
            settings.warn_processing_ms,
            settings.error_after_ms,
            settings.max_batch,
            settings.max_wait_ms,
        )
        self._predictor = predictor
        self._limits = settings.codec_limits()
        self._inbox: LatestInbox[_Inbound] = LatestInbox(settings.inbox_depth)
        self._outbox: queue.Queue = queue.Queue()
        self._errors_pending = 0
        self._errors_lock = threading.Lock()
        self._mounts = SensorMounts(settings, on_update=self._mount_updated)  # predictor thread only
        self._heap = HeapTrimmer(settings.heap_trim_period_s)  # predictor thread only
        self._draining = threading.Event()
        # Held while a batch's results are published; once _abandoned is set (the drain timed out and its
        # in-flight clouds were counted as dropped) the predictor thread publishes nothing more.
        self._publish_lock = threading.Lock()
        self._abandoned = False
        self._ready = threading.Event()
        self._startup_error: BaseException | None = None
        self._score_thresh: tuple[float, ...] | None = None  # per class of the model; set when it loads
        self._session: zenoh.Session | None = None
        self._subscriber: zenoh.Subscriber | None = None
        self._queryable: zenoh.Queryable | None = None
        self._token: zenoh.LivelinessToken | None = None
        self._role_token: zenoh.LivelinessToken | None = None
        self._liveliness_sub: zenoh.Subscriber | None = None
        # ROS 2 (rmw_zenoh): one subscriber per topic; the node (outputs, graph tokens) once the session is open
        self._ros_sensors = settings.ros2_sensors()  # topic -> sensor id
        self._ros_subscribers: list[zenoh.Subscriber] = []
        self._ros: RosNode | None = None
        self._ros_in_seq: dict[str, int] = {}  # per ROS sensor, for clouds without an rmw attachment
        self._threads: list[threading.Thread] = []
        self.ownership: Ownership
        if settings.sharding == "static":
            self.ownership = StaticOwnership(settings.worker_id, settings.static_sensors)
        else:
            self.ownership = Membership(
                settings.worker_id,
                settings.membership_key,
                on_change=lambda: self._outbox.put(("health", None)),
            )

    # ----------------------------------------------------------------------------------------- lifecycle
    def start(self, ready_timeout_s: float = 600.0) -> None:
        """Open the session, declare everything, load and warm up the model; returns once ready.

        Raises StartupError when the session, the model or the warm-up fails.
        """
        s = self.settings
        session = self._session = open_session(s)
        try:
            self._claim_input_key()
        except StartupError:
            self._close()
            raise
        self._pub_det = session.declare_publisher(s.detections_key, **self._small_qos())
        self._pub_lat = session.declare_publisher(s.latency_key, **self._small_qos())
        self._pub_health = session.declare_publisher(s.health_key, **self._small_qos())
        self._pub_err = session.declare_publisher(s.errors_key, **self._small_qos())
        self._queryable = session.declare_queryable(self.health_query_key, self._on_query)
        if self._ros_sensors:
            self._ros = RosNode.plan(s, str(session.info.zid()))
            self._ros.declare_publishers(session)
        self._threads = [
            threading.Thread(target=self._outbox_loop, name="fsd-outbox", daemon=True),
            threading.Thread(target=self._predictor_loop, name="fsd-predictor", daemon=True),
        ]
        for thread in self._threads:
            thread.start()
        deadline = time.monotonic() + ready_timeout_s
        while not self._ready.wait(0.1):
            if self._startup_error is not None or time.monotonic() > deadline:
                self._abort()
                raise self._startup_error or StartupError("the model did not become ready in time")
        # Intake starts only once the model is warm: no cloud waits behind the model load.
        if isinstance(self.ownership, Membership):
            self._join_pool(self.ownership)
        self._subscriber = session.declare_subscriber(s.input_key, self._on_cloud)
        for topic, sensor_id in self._ros_sensors.items():
            key = subscription_key(topic, domain=s.ros2_domain)
            self._ros_subscribers.append(
                session.declare_subscriber(key, partial(self._on_ros_cloud, sensor_id=sensor_id))
            )
        if self._ros is not None:
            self._ros.declare_graph(session)
        if isinstance(self.ownership, Membership):
            self._token = session.liveliness().declare_token(f"{s.membership_key}/{s.worker_id}")
        self.monitor.set_state("ready")
        self._outbox.put(("health", None))

    def _claim_input_key(self, timeout_s: float = 1.0) -> None:
        """Refuse to start next to a worker of the other sharding kind on the same input key; then say ours.

        Static workers do not join the dynamic pool, so a dynamic and a static worker on one input key would
        both process its sensors (every frame twice). Each worker holds the liveliness token
        ``fsd/sharding/<hash of input_key>/<sharding>/<worker_id>``; a worker that finds a token of the other
        kind at start-up raises StartupError. (Two workers starting within the same instant can still miss
        each other; overlapping but different keys are not detected: give the two kinds disjoint key spaces.)
        """
        s = self.settings
        digest = hashlib.blake2b(s.input_key.encode(), digest_size=8).hexdigest()
        other = "static" if s.sharding == "dynamic" else "dynamic"
        found = []
        liveliness = self._open_session().liveliness()
        for reply in liveliness.get(f"{_SHARDING_KEY}/{digest}/{other}/*", timeout=timeout_s):
            if reply.ok is not None:
                found.append(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        if found:
            raise StartupError(
                f"{other} worker(s) {sorted(found)} already serve input key {s.input_key!r}; a {s.sharding} worker "
                "on the same key would process the same sensors again. Give static and dynamic workers disjoint "
                "input keys (docs/SCALING.md)."
            )
        self._role_token = liveliness.declare_token(f"{_SHARDING_KEY}/{digest}/{s.sharding}/{s.worker_id}")

    def _join_pool(self, membership: Membership, timeout_s: float = 2.0) -> None:
        """Watch the pool's tokens (history subscriber), then list the live ones once before intake starts.

        The subscriber's history arrives asynchronously; the get makes sure the first cloud is already judged
        against the full member set (otherwise a joining worker would briefly think it owns everything).
        """
        pattern = f"{self.settings.membership_key}/*"
        liveliness = self._open_session().liveliness()
        self._liveliness_sub = liveliness.declare_subscriber(pattern, membership.on_sample, history=True)
        since_ns = time.monotonic_ns()
        found = []
        for reply in liveliness.get(pattern, timeout=timeout_s):
            if reply.ok is not None:
                member = worker_from_key(self.settings.membership_key, str(reply.ok.key_expr))
                if member is not None:
                    found.append(member)
        membership.seed(found, since_ns)

    def _open_session(self) -> zenoh.Session:
        """The worker's session; RuntimeError when start() has not opened it (or stop() closed it)."""
        if self._session is None:
            raise RuntimeError(
                f"worker {self.settings.worker_id!r} has no open zenoh session: call start() first"
            )
        return self._session

    @property
    def ros(self) -> RosNode | None:
        """The worker's ROS 2 node (graph tokens, outputs), once start() opened the session; None without ROS 2."""
        return self._ros

    @property
    def health_query_key(self) -> str:
        return f"{self.settings.health_key}/{self.settings.worker_id}"

    def stop(self, timeout_s: float | None = None, force: threading.Event | None = None) -> bool:
        """Stop intake, drain in-flight work, publish 'stopped', close; returns whether the drain finished.

        The drain waits up to timeout_s (default drain_timeout_s), or until force is set. A batch still in
        the model then is given up: its clouds count as dropped and its results, should the model return,
        are never published. The session is closed in every case.
        """
        timeout_s = self.settings.drain_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        self.monitor.set_state("draining")
        for entity in (self._subscriber, self._token, *self._ros_subscribers):
            if entity is not None:
                entity.undeclare()
        self._subscriber = self._token = None
        self._ros_subscribers = []
        self._outbox.put(("health", None))
        self._draining.set()
        self._inbox.close()
        predictor = self._threads[1]
        while predictor.is_alive() and time.monotonic() < deadline and not (force and force.is_set()):
            predictor.join(min(0.1, max(0.0, deadline - time.monotonic())))
        drained = not predictor.is_alive()
        if not drained:
            with self._publish_lock:  # waits for at most one put of a batch being published now
                self._abandoned = True
                self.monitor.abandon_in_flight()
        # Clouds still queued (drain timed out, or a callback finished after intake stopped) count as dropped.
        self.monitor.discarded([sid for sid, _ in self._inbox.clear()])
        self._outbox.put(("stop", None))
        self._threads[0].join(max(1.0, deadline - time.monotonic()) if drained else 1.0)
        self.monitor.set_state("stopped")
        self._publish_health()
        self._close()
        return drained

    def threads_alive(self) -> bool:
        """Whether a worker thread still runs (after a drain timeout: the model is still busy)."""
        return any(thread.is_alive() for thread in self._threads)

    def _abort(self) -> None:
        self._draining.set()
        self._inbox.close()
        self._outbox.put(("stop", None))
        for thread in self._threads:
            thread.join(5.0)
        self._close()

    def _close(self) -> None:
        if self._ros is not None:
            self._ros.undeclare_graph()
        if self._role_token is not None:
            self._role_token.undeclare()
            self._role_token = None
        if self._liveliness_sub is not None:
            self._liveliness_sub.undeclare()
            self._liveliness_sub = None
        if self._queryable is not None:
            self._queryable.undeclare()
            self._queryable = None
        if self._session is not None:
            self._session.close()
            self._session = None

    @staticmethod
    def _small_qos() -> dict:
        return {
            "encoding": JSON,
            # BLOCK, not DROP: under CPU starvation DROP lost small outputs here (its 1 ms wait_before_drop);
            # outputs are small and published from the outbox thread, so a slow consumer never stalls the model.
            "congestion_control": zenoh.CongestionControl.BLOCK,
            "priority": zenoh.Priority.REAL_TIME,
            "express": True,
        }

    # ----------------------------------------------------------------------------- zenoh callbacks (edge)
    def _on_cloud(self, sample: zenoh.Sample) -> None:
        """Subscriber callback: decode, validate, enqueue. Never blocks, never calls zenoh.

        Every message ends in exactly one of processed / dropped / rejected / not_owned: when handling it
        raises (a bug, or an ErrorV1 that cannot be built from the message's values) nothing has been counted
        yet, and the last resort counts it as rejected with a minimal ErrorV1.
        """
        key = str(sample.key_expr)
        sensor_id = sensor_from_key(self.settings.input_key, key)
        try:
            self._handle_cloud(sample, key, sensor_id)
        except Exception as exc:
            self._reject_last_resort(key, sensor_id, exc)

    def _handle_cloud(self, sample: zenoh.Sample, key: str, sensor_id: str) -> None:
        """The counters move only as the last step of each path (so the last resort never counts twice)."""
        t0 = time.monotonic_ns()
        if self.monitor.num_sensors() >= self.settings.max_sensors and not self.monitor.has_sensor(sensor_id):
            self._reject_unknown(key, sensor_id)
            return
        if not self.ownership.owns(sensor_id):  # before decoding: another worker serves this sensor
            self.monitor.not_owned(sensor_id, key)
            return
        try:
            cloud = decode_cloud(sample.payload.to_bytes(), self._limits, sensor_id)
        except CloudRejected as exc:
            self._refuse(key, sensor_id, exc)
            return
        inbound = _Inbound(key, cloud, t0, (time.monotonic_ns() - t0) / 1e6)
        self._inbox.put(sensor_id, inbound, lambda d: self.monitor.queued(sensor_id, key, d is not None))

    def _refuse(self, key: str, sensor_id: str, exc: CloudRejected) -> None:
        """A cloud the codec refused: its ErrorV1 queued and counted rejected (or the last resort)."""
        try:
            err = exc.to_error(key, self.settings.worker_id, sensor_id)
        except Exception as build_exc:  # e.g. a header value that does not fit ErrorV1
            self._reject_last_resort(key, sensor_id, build_exc, exc)
            return
        self._reject(key, sensor_id, err)

    def _on_ros_cloud(self, sample: zenoh.Sample, sensor_id: str) -> None:
        """Subscriber callback of one ROS 2 topic: as _on_cloud, for CDR sensor_msgs/msg/PointCloud2."""
        key = str(sample.key_expr)
        try:
            self._handle_ros_cloud(sample, key, sensor_id)
        except Exception as exc:
            self._reject_last_resort(key, sensor_id, exc)

    def _handle_ros_cloud(self, sample: zenoh.Sample, key: str, sensor_id: str) -> None:
        """Decode a PointCloud2 into the pipeline's DecodedCloud (header frame_id and stamp kept); counters last.

        seq is rmw_zenoh's attachment sequence number when the sample carries one, else this worker's count
        of the topic's messages (from 0).
        """
        t0 = time.monotonic_ns()
        if self.monitor.num_sensors() >= self.settings.max_sensors and not self.monitor.has_sensor(sensor_id):
            self._reject_unknown(key, sensor_id)
            return
        if not self.ownership.owns(sensor_id):
            self.monitor.not_owned(sensor_id, key)
            return
        # one subscriber (one callback thread) per topic and sensor: this counter has a single writer
        count = self._ros_in_seq.get(sensor_id, 0)
        self._ros_in_seq[sensor_id] = count + 1
        raw = sample.attachment
        attachment = decode_attachment(None if raw is None else raw.to_bytes())
        seq = count if attachment is None or attachment.sequence_number < 0 else attachment.sequence_number
        try:
            cloud = decoded_cloud(decode_pointcloud2(sample.payload.to_bytes(), self._limits), sensor_id, seq)
        except CloudRejected as exc:
            exc.seq = seq
            self._refuse(key, sensor_id, exc)
            return
        inbound = _Inbound(key, cloud, t0, (time.monotonic_ns() - t0) / 1e6, ros=True)
        self._inbox.put(sensor_id, inbound, lambda d: self.monitor.queued(sensor_id, key, d is not None))

    def _reject_last_resort(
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
            self._queue_error(err)
        self._log_once(
            "last-resort", f"fsd-service: a message on {key!r} was refused by the last resort: {what}"
        )

    def _log_once(self, tag: str, line: str) -> None:
        """Print line to the worker's log the first time tag is seen (a flood must not flood the log)."""
        if tag in self._logged:
            return
        self._logged.add(tag)
        self._log_line(line)

    def _log_line(self, line: str) -> None:
        try:
            print(line, file=self._log, flush=True)
        except Exception:  # a closed or broken log never takes the worker down
            pass

    def _reject_unknown(self, key: str, sensor_id: str) -> None:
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
        self._queue_error(err)

    def _reject(self, key: str, sensor_id: str, err: ErrorV1, in_flight: bool = False) -> None:
        self._queue_error(err)
        self.monitor.rejected(sensor_id, key, err, in_flight=in_flight)  # last: see _handle_cloud

    def _queue_error(self, err: ErrorV1) -> None:
        with self._errors_lock:
            if self._errors_pending >= _ERROR_OUTBOX:
                self.monitor.errors_not_published += 1
                return
            self._errors_pending += 1
        self._outbox.put(("error", err))

    def _on_query(self, query: zenoh.Query) -> None:
        """Queryable callback: hand the query to the outbox thread, which replies."""
        self._outbox.put(("query", query))

    # ------------------------------------------------------------------------------------ predictor thread
    def _predictor_loop(self) -> None:
        try:
            if self._predictor is None:
                self._predictor = load_predictor(
                    self.settings.checkpoint, self.settings.device, self.settings.debug_extra_latency_ms
                )
            self.monitor.model = model_info(self._predictor.detector)
            if self._ros is not None:
                self._ros.set_model(self._predictor.detector)
            try:
                self._score_thresh = self.settings.score_thresholds(self._predictor.class_names)
                if self._score_thresh is None:  # the checkpoint's reporting threshold, for every class
                    from fsd.tasks import report_thresh

                    default = report_thresh(self._predictor.detector)
                    self._score_thresh = (default,) * len(self._predictor.class_names)
            except ValueError as exc:
                raise StartupError(f"--score-thresh / FSD_SCORE_THRESH: {exc}") from None
            self._outbox.put(("health", None))
            self._predictor.warm_up(self.settings.warmup_points)
        except BaseException as exc:  # reported to start(), which raises it in the main thread
            self._startup_error = (
                exc if isinstance(exc, StartupError) else StartupError(f"warm-up failed: {exc}")
            )
            return
        self._ready.set()
        max_wait_s = self.settings.max_wait_ms / 1e3
        while True:
            batch = collect_batch(
                self._inbox,
                self.settings.max_batch,
                max_wait_s,
                one_per_sensor=self.settings.inbox_depth == 1,
            )
            if batch:
                self._run_batch(batch)
                self._heap.maybe_trim()  # under continuous load: rarely (service.memory)
            elif self._draining.is_set():
                return
            else:
                self._heap.maybe_trim(idle=True)  # no cloud for a poll interval: RSS follows live memory

    def _transform_for(self, sensor_id: str, item: _Inbound) -> SensorTransform:
        """The sensor's transform into the canonical frame: its settings entry, else its mount estimate.

        The cloud (still in the sensor frame) feeds the sensor's estimate first when a fit is due (service.mount);
        a cloud in the canonical frame (frame_id 'canonical') gets the identity and no estimate.
        """
        cloud = item.cloud
        try:
            return self._mounts.transform_for(
                sensor_id, item.key, cloud.points, cloud.msg.fields, frame_id=cloud.msg.frame_id
            )
        except (
            Exception
        ) as exc:  # a failing estimate never stops serving: the cloud keeps the current transform
            self._log_once(
                f"mount-error:{sensor_id}",
                f"fsd-service: warning: the mount estimate of sensor {sensor_id!r} failed "
                f"({type(exc).__name__}: {exc}); its current transform is kept",
            )
            mount = self._mounts.get(sensor_id, item.key)
            return IDENTITY if mount is None else mount.transform

    def _mount_updated(self, sensor_id: str, key: str, mount: SensorMount, changed: bool) -> None:
        """Health gets every update of a sensor's mount; the log gets each change of its status once."""
        self.monitor.set_mount(sensor_id, mount_message(mount))
        if mount.source == "off":
            self._log_once(
                f"unconfigured:{sensor_id}",
                f"fsd-service: warning: sensor {sensor_id!r} ({key!r}) matches no --sensors entry and mount "
                "estimation is off (--no-calibrate): its clouds are taken as canonical (ground at z = 0, "
                'intensity in [0, 1]); boxes are likely wrong otherwise. Add e.g. {"sensor_id": "'
                + sensor_id
                + '", "z_offset": 1.73}.',
            )
        elif mount.source == "estimated" and changed and mount.estimate is not None:
            est = mount.estimate
            level = "" if est.ok or est.status == "pending" else "warning: "
            # not ok after an ok estimate: that one stays applied (held)
            if mount.held and mount.last_ok is not None:
                said = (
                    f"mount {est.status}: {est.reason}; the last ok transform is kept "
                    f"({mount.last_ok.summary()})"
                )
            else:
                said = est.summary() + (" (applied)" if est.ok else "")
            self._log_line(
                f"fsd-service: {level}sensor {sensor_id!r} ({key!r}) has no --sensors entry; estimated {said}"
            )

    def _run_batch(self, batch: list[tuple[str, _Inbound]]) -> None:
        started_ns = time.monotonic_ns()
        self.monitor.taken([sid for sid, _ in batch])
        transforms = [self._transform_for(sid, item) for sid, item in batch]
        clouds = [
            model_points(item.cloud.points, item.cloud.msg.fields, tf)
            for (_, item), tf in zip(batch, transforms, strict=True)
        ]
        predictor, model = self._predictor, self.monitor.model
        if predictor is None or model is None:  # never: both are set before the loop takes its first batch
            raise RuntimeError("a batch reached the model before the predictor was loaded")
        try:
            results = predictor.predict(clouds, transforms)
        except Exception as exc:  # the worker keeps serving; each cloud of the batch gets an ErrorV1
            self.monitor.batch_failed(f"{type(exc).__name__}: {exc}")
            with self._publish_lock:
                if not self._abandoned:
                    self._reject_batch(batch, exc)
            return
        infer_ms = (time.monotonic_ns() - started_ns) / 1e6
        self.monitor.batch_done(infer_ms)
        with self._publish_lock:
            if self._abandoned:  # the drain timed out meanwhile: these clouds were counted as dropped
                return
            for (sid, item), det in zip(batch, results, strict=True):
                if self._score_thresh is not None:
                    det = det.above(self._score_thresh)
                timing = FrameTimingV1(
                    decode_ms=item.decode_ms,
                    queue_ms=max(0.0, (started_ns - item.received_ns) / 1e6),
                    batch_size=len(batch),
                    infer_ms=infer_ms,
                )
                msg = detections_message(det, item.cloud.msg, self.settings.worker_id, model, timing)
                self._publish_detections(_Result(sid, item, msg))  # on this thread: no extra hand-off

    def _reject_batch(self, batch: list[tuple[str, _Inbound]], exc: Exception) -> None:
        """Every cloud of a batch the model raised on gets an ErrorV1 (counted rejected, no longer in flight)."""
        for sid, item in batch:
            err = CloudRejected("inference", f"the model raised {type(exc).__name__}: {exc}", field="points")
            err.seq = item.cloud.msg.seq
            self._reject(item.key, sid, err.to_error(item.key, self.settings.worker_id, sid), in_flight=True)

    # --------------------------------------------------------------------------------------- outbox thread
    def _outbox_loop(self) -> None:
        period = self.settings.health_period_s
        next_health = time.monotonic()
        while True:
            timeout = max(0.0, next_health - time.monotonic())
            try:
                kind, item = self._outbox.get(timeout=timeout)
            except queue.Empty:
                kind, item = "tick", None
            if kind == "stop":
                return
            if kind == "error":
                with self._errors_lock:
                    self._errors_pending -= 1
                self._pub_err.put(item.model_dump_json())
            elif kind == "query":
                self._reply_health(item)
            elif kind == "health":
                self._publish_health()
            if time.monotonic() >= next_health:
                self._publish_health()
                next_health = time.monotonic() + period

    def _publish_detections(self, result: _Result) -> None:
        t0 = time.monotonic_ns()
        msg = result.message
        self._pub_det.put(msg.model_dump_json())
        if result.inbound.ros:
            self._publish_ros(msg)
        t1 = time.monotonic_ns()
        header: PointCloudV1 = result.inbound.cloud.msg
        self.monitor.processed(result.sensor_id, header.seq, header.stamp_ns)
        latency = LatencyV1(
            worker_id=self.settings.worker_id,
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
        if self._ros is None:
            return
        try:
            self._ros.publish(msg)
        except ValueError as exc:  # e.g. a stamp past 2038 (int32 seconds): DetectionsV1 is out already
            self._log_once(
                f"ros-encode:{msg.sensor_id}",
                f"fsd-service: warning: no ROS 2 detections for sensor {msg.sensor_id!r}: {exc}",
            )

    def _publish_health(self) -> None:
        if self._session is not None:
            self._pub_health.put(self.monitor.health(self.ownership).model_dump_json())

    def _reply_health(self, query: zenoh.Query) -> None:
        try:
            health = self.monitor.health(self.ownership)
            query.reply(self.health_query_key, health.model_dump_json(), encoding=JSON)
        finally:
            query.drop()


def _sharding_line(ownership: Ownership) -> str:
    if isinstance(ownership, StaticOwnership):
        which = ", ".join(sorted(ownership.sensors)) or "every sensor of the input key"
        return f"static sharding: {which}"
    return f"dynamic sharding over {ownership.membership_key}/*: members {list(ownership.members())}"


def run_worker(settings: WorkerSettings, predictor: Predictor | None = None, log=sys.stderr) -> int:
    """The whole life of ``fsd-service run``: start, serve until SIGTERM/SIGINT, drain, exit code.

    Exit codes: 0 after a clean drain; 1 when the drain timed out (the clouds still in the model are counted
    as dropped); 130 when a second signal cut the drain short. In every case intake stops, "stopped" is
    published and the zenoh session is closed first. A third signal exits at once (130, nothing closed).
    Raises StartupError when the worker cannot start.

    When the model is still busy after the drain (codes 1 and 130) the process ends with ``os._exit``: letting
    the interpreter tear down while a thread is inside torch aborts (``terminate called without an active
    exception``, exit -6 / 134).
    """
    stop = threading.Event()
    force = threading.Event()

    def on_signal(signum: int, _frame) -> None:
        name = signal.Signals(signum).name
        if not stop.is_set():
            stop.set()
        elif not force.is_set():
            force.set()
            print(
                f"fsd-service: second signal ({name}), exiting now (closing the session)",
                file=log,
                flush=True,
            )
        else:
            print(f"fsd-service: third signal ({name}), exiting immediately", file=log, flush=True)
            os._exit(130)

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        worker = Worker(settings, predictor, log=log)
        print(
            f"fsd-service: worker {settings.worker_id} starting (model {settings.checkpoint!r})",
            file=log,
            flush=True,
        )
        worker.start()
        info = worker.monitor.model
        what = "model unknown" if info is None else f"{info.name} {info.version} on {info.device}"
        ros = ""
        if worker.ros is not None:
            ros = (
                f"; ROS 2 domain {settings.ros2_domain}: PointCloud2 from {list(settings.ros2_topics)}, "
                f"{worker.ros.describe()}"
            )
        print(
            f"fsd-service: ready: {what}; listening on {settings.listen}, "
            f"clouds from {settings.input_key!r}{ros}; health at {worker.health_query_key!r}; "
            f"{_sharding_line(worker.ownership)}",
            file=log,
            flush=True,
        )
        while not stop.wait(0.2):
            pass
        print("fsd-service: draining", file=log, flush=True)
        drained = worker.stop(force=force)
        counts = worker.monitor.health().sensors
        kinds = ("received", "processed", "dropped", "rejected", "not_owned")
        total = {k: sum(getattr(s, k) for s in counts) for k in kinds}
        how = "drained" if drained else ("forced" if force.is_set() else "drain timed out")
        print(f"fsd-service: stopped ({how}): {total}; session closed", file=log, flush=True)
        code = 0 if drained else (130 if force.is_set() else 1)
        if worker.threads_alive():
            for stream in (log, sys.stdout, sys.stderr):
                try:
                    stream.flush()
                except Exception:  # a closed stream must not turn a clean stop into a crash
                    pass
            os._exit(code)
        return code
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
