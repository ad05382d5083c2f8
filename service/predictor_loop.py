"""The predictor thread: load and warm up the model, then collect micro-batches, infer and publish.

Each batch's clouds are moved into the canonical frame (their sensor's settings entry or mount estimate,
service.mount), run through the model together (service.predictor), filtered by the per-class score
thresholds, and published at once on this thread (service.outbox.ResultPublisher). A batch the model raises
on gets an ErrorV1 per cloud and the worker keeps serving. Between batches, and when no cloud came for a
poll interval, the heap is trimmed (service.memory).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from schemas import FrameTimingV1
from service.codec import CloudRejected
from service.convert import detections_message, model_info, mount_message
from service.health import Monitor
from service.inbox import LatestInbox, collect_batch
from service.intake import Inbound, Rejections
from service.log import WorkerLog
from service.memory import HeapTrimmer
from service.mount import SensorMount, SensorMounts
from service.outbox import Result, ResultPublisher
from service.predictor import IDENTITY, Predictor, SensorTransform, load_predictor, model_points
from service.settings import StartupError, WorkerSettings


class PredictorLoop:
    """``run`` is the predictor thread; ``ready`` is set (or ``startup_error``) once the model is warm.

    ``drain`` makes ``run`` return once the inbox is closed and empty; ``abandon`` (the drain timed out)
    counts the batch in the model as dropped and publishes nothing more.
    """

    def __init__(
        self,
        settings: WorkerSettings,
        monitor: Monitor,
        inbox: LatestInbox[Inbound],
        publisher: ResultPublisher,
        rejections: Rejections,
        log: WorkerLog,
        predictor: Predictor | None = None,
        on_loaded: Callable[[], None] | None = None,
    ):
        """on_loaded runs once the model is loaded (before its warm-up), e.g. to publish health."""
        self.settings = settings
        self.monitor = monitor
        self.inbox = inbox
        self.publisher = publisher
        self.rejections = rejections
        self._log = log
        self.predictor = predictor
        self._on_loaded = on_loaded
        self.mounts = SensorMounts(settings, on_update=self._mount_updated)  # predictor thread only
        self.heap = HeapTrimmer(settings.heap_trim_period_s)  # predictor thread only
        self.ready = threading.Event()
        self.startup_error: BaseException | None = None
        self.score_thresh: tuple[float, ...] | None = None  # per class of the model; set when it loads
        self._draining = threading.Event()
        # Held while a batch's results are published; once _abandoned is set (the drain timed out and its
        # in-flight clouds were counted as dropped) the predictor thread publishes nothing more.
        self._publish_lock = threading.Lock()
        self._abandoned = False

    def drain(self) -> None:
        """Return from ``run`` once a batch collection finds nothing (close the inbox too)."""
        self._draining.set()

    def abandon(self) -> None:
        """The drain timed out: count the clouds in the model as dropped; their results are never published."""
        with self._publish_lock:  # waits for at most one put of a batch being published now
            self._abandoned = True
            self.monitor.abandon_in_flight()

    # ------------------------------------------------------------------------------------ predictor thread
    def run(self) -> None:
        try:
            self._load()
        except BaseException as exc:  # reported to Worker.start(), which raises it in the main thread
            self.startup_error = (
                exc if isinstance(exc, StartupError) else StartupError(f"warm-up failed: {exc}")
            )
            return
        self.ready.set()
        max_wait_s = self.settings.max_wait_ms / 1e3
        while True:
            batch = collect_batch(
                self.inbox,
                self.settings.max_batch,
                max_wait_s,
                one_per_sensor=self.settings.inbox_depth == 1,
            )
            if batch:
                self._run_batch(batch)
                self.heap.maybe_trim()  # under continuous load: rarely (service.memory)
            elif self._draining.is_set():
                return
            else:
                self.heap.maybe_trim(idle=True)  # no cloud for a poll interval: RSS follows live memory

    def _load(self) -> None:
        """Load the model (unless given), set the score thresholds and warm it up."""
        if self.predictor is None:
            self.predictor = load_predictor(
                self.settings.checkpoint, self.settings.device, self.settings.debug_extra_latency_ms
            )
        self.monitor.model = model_info(self.predictor.detector)
        self.publisher.set_model(self.predictor.detector)
        try:
            self.score_thresh = self.settings.score_thresholds(self.predictor.class_names)
            if self.score_thresh is None:  # the checkpoint's reporting threshold, for every class
                from fsd.tasks import report_thresh  # fsd.tasks pulls in training and evaluation

                default = report_thresh(self.predictor.detector)
                self.score_thresh = (default,) * len(self.predictor.class_names)
        except ValueError as exc:
            raise StartupError(f"--score-thresh / FSD_SCORE_THRESH: {exc}") from None
        if self._on_loaded is not None:
            self._on_loaded()
        self.predictor.warm_up(self.settings.warmup_points)

    def transform_for(self, sensor_id: str, item: Inbound) -> SensorTransform:
        """The sensor's transform into the canonical frame: its settings entry, else its mount estimate.

        The cloud (still in the sensor frame) feeds the sensor's estimate first when a fit is due (service.mount);
        a cloud in the canonical frame (frame_id 'canonical') gets the identity and no estimate.
        """
        cloud = item.cloud
        try:
            return self.mounts.transform_for(
                sensor_id, item.key, cloud.points, cloud.msg.fields, frame_id=cloud.msg.frame_id
            )
        except (
            Exception
        ) as exc:  # a failing estimate never stops serving: the cloud keeps the current transform
            self._log.once(
                f"mount-error:{sensor_id}",
                f"fsd-service: warning: the mount estimate of sensor {sensor_id!r} failed "
                f"({type(exc).__name__}: {exc}); its current transform is kept",
            )
            mount = self.mounts.get(sensor_id, item.key)
            return IDENTITY if mount is None else mount.transform

    def _mount_updated(self, sensor_id: str, key: str, mount: SensorMount, changed: bool) -> None:
        """Health gets every update of a sensor's mount; the log gets each change of its status once."""
        self.monitor.set_mount(sensor_id, mount_message(mount))
        if mount.source == "off":
            self._log.once(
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
            self._log.line(
                f"fsd-service: {level}sensor {sensor_id!r} ({key!r}) has no --sensors entry; estimated {said}"
            )

    def _run_batch(self, batch: list[tuple[str, Inbound]]) -> None:
        started_ns = time.monotonic_ns()
        self.monitor.taken([sid for sid, _ in batch])
        transforms = [self.transform_for(sid, item) for sid, item in batch]
        clouds = [
            model_points(item.cloud.points, item.cloud.msg.fields, tf)
            for (_, item), tf in zip(batch, transforms, strict=True)
        ]
        predictor, model = self.predictor, self.monitor.model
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
                if self.score_thresh is not None:
                    det = det.above(self.score_thresh)
                timing = FrameTimingV1(
                    decode_ms=item.decode_ms,
                    queue_ms=max(0.0, (started_ns - item.received_ns) / 1e6),
                    batch_size=len(batch),
                    infer_ms=infer_ms,
                )
                msg = detections_message(det, item.cloud.msg, self.settings.worker_id, model, timing)
                self.publisher.publish(Result(sid, item, msg))  # on this thread: no extra hand-off

    def _reject_batch(self, batch: list[tuple[str, Inbound]], exc: Exception) -> None:
        """Every cloud of a batch the model raised on gets an ErrorV1 (counted rejected, no longer in flight)."""
        for sid, item in batch:
            err = CloudRejected("inference", f"the model raised {type(exc).__name__}: {exc}", field="points")
            err.seq = item.cloud.msg.seq
            self.rejections.reject(
                item.key, sid, err.to_error(item.key, self.settings.worker_id, sid), in_flight=True
            )
