"""Detection worker: zenoh clouds in, micro-batched FSD inference, detections / latency / health / errors out.

``Worker`` is the composition root: it wires the parts below and owns the lifecycle
starting -> ready -> draining -> stopped. Threads (docs/ARCHITECTURE.md §4.1: zenoh is an edge):

- zenoh's subscriber threads run the intakes (service.intake): ``CloudIntake`` for the input key,
  ``RosIntake`` for each ROS 2 topic (``ros2_topics``, rmw_zenoh's key). Each skips (undecoded, counted
  ``not_owned``) a cloud of a sensor another worker owns (service.membership), else decodes and validates it
  (bounded, no zenoh calls, no waiting), then puts it in the per-sensor latest-wins inbox (service.inbox)
  or queues an ErrorV1 (``Rejections``).
- zenoh's liveliness subscriber thread updates the live member set of the dynamic pool (never blocks).
- the predictor thread (service.predictor_loop) loads and warms up the model, then loops: collect a
  micro-batch, infer, publish each cloud's DetectionsV1 and LatencyV1 (service.outbox.ResultPublisher: no
  hand-off to another thread, one less wake-up per frame), and for a ROS 2 input also a
  vision_msgs/msg/Detection3DArray on the ROS output topic (and an Autoware DetectedObjects with
  ``ros2_autoware_topic``): service.ros2_node holds these and the node's graph tokens.
- the outbox thread (service.outbox.Outbox) publishes errors (queued by the intakes), health every period,
  and replies to health queries (queued by the queryable callback) on the concrete key.
- the main thread opens the session, waits for a signal and runs the lifecycle.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from typing import TextIO

import zenoh

from service.health import Monitor
from service.inbox import LatestInbox
from service.intake import CloudIntake, Inbound, Rejections, RosIntake
from service.log import WorkerLog
from service.membership import Membership, Ownership, StaticOwnership, claim_input_key, join_pool
from service.outbox import Outbox, ResultPublisher
from service.predictor import Predictor
from service.predictor_loop import PredictorLoop
from service.ros2_node import RosNode
from service.settings import StartupError, WorkerSettings
from service.transport import open_session


class Worker:
    """One detection worker on one zenoh session; ``start`` then ``stop``, or ``run_worker`` for the whole life.

    Its parts, each usable alone: ``intake`` and ``ros_intake`` (zenoh callbacks into ``inbox``),
    ``rejections`` (ErrorV1s onto ``outbox``), ``loop`` (the predictor thread, publishing through
    ``publisher``), ``outbox`` (errors and health), ``ownership`` (static or dynamic sharding) and
    ``monitor`` (the counters health reports).
    """

    def __init__(
        self, settings: WorkerSettings, predictor: Predictor | None = None, log: TextIO | None = None
    ):
        self.settings = settings
        self.log = WorkerLog(sys.stderr if log is None else log)
        self.monitor = Monitor(
            settings.worker_id,
            settings.warn_processing_ms,
            settings.error_after_ms,
            settings.max_batch,
            settings.max_wait_ms,
        )
        self.inbox: LatestInbox[Inbound] = LatestInbox(settings.inbox_depth)
        self.outbox = Outbox(
            lambda: self.monitor.health(self.ownership),
            self.health_query_key,
            settings.health_period_s,
            on_overflow=self._error_not_published,
        )
        self.ownership: Ownership
        if settings.sharding == "static":
            self.ownership = StaticOwnership(settings.worker_id, settings.static_sensors)
        else:
            self.ownership = Membership(
                settings.worker_id, settings.membership_key, on_change=self.outbox.request_health
            )
        self.rejections = Rejections(settings, self.monitor, self.outbox.queue_error, self.log)
        parts = (settings, self.monitor, self.ownership, self.inbox, self.rejections)
        self.intake = CloudIntake(*parts)
        self.ros_intake = RosIntake(*parts)
        self.publisher = ResultPublisher(settings, self.monitor, self.log)
        self.loop = PredictorLoop(
            settings,
            self.monitor,
            self.inbox,
            self.publisher,
            self.rejections,
            self.log,
            predictor,
            on_loaded=self.outbox.request_health,
        )
        self._session: zenoh.Session | None = None
        self._token: zenoh.LivelinessToken | None = None
        self._role_token: zenoh.LivelinessToken | None = None
        self._liveliness_sub: zenoh.Subscriber | None = None
        # ROS 2 (rmw_zenoh): the node (outputs, graph tokens) once the session is open
        self._ros: RosNode | None = None
        self._threads: list[threading.Thread] = []

    def _error_not_published(self) -> None:
        self.monitor.errors_not_published += 1

    # ----------------------------------------------------------------------------------------- lifecycle
    def start(self, ready_timeout_s: float = 600.0) -> None:
        """Open the session, declare everything, load and warm up the model; returns once ready.

        Raises StartupError when the session, the model or the warm-up fails.
        """
        s = self.settings
        session = self._session = open_session(s)
        try:
            self._role_token = claim_input_key(self._open_session().liveliness(), s)
        except StartupError:
            self._close()
            raise
        self.publisher.declare(session)
        self.outbox.declare(session, s.health_key, s.errors_key)
        if self.ros_intake.sensors:
            self._ros = RosNode.plan(s, str(session.info.zid()))
            self._ros.declare_publishers(session)
            self.publisher.ros = self._ros
        self._threads = [
            threading.Thread(target=self.outbox.run, name="fsd-outbox", daemon=True),
            threading.Thread(target=self.loop.run, name="fsd-predictor", daemon=True),
        ]
        for thread in self._threads:
            thread.start()
        deadline = time.monotonic() + ready_timeout_s
        while not self.loop.ready.wait(0.1):
            if self.loop.startup_error is not None or time.monotonic() > deadline:
                self._abort()
                raise self.loop.startup_error or StartupError("the model did not become ready in time")
        # Intake starts only once the model is warm: no cloud waits behind the model load.
        if isinstance(self.ownership, Membership):
            self._liveliness_sub = join_pool(self._open_session().liveliness(), self.ownership)
        self.intake.declare(session)
        self.ros_intake.declare(session)
        if self._ros is not None:
            self._ros.declare_graph(session)
        if isinstance(self.ownership, Membership):
            self._token = session.liveliness().declare_token(f"{s.membership_key}/{s.worker_id}")
        self.monitor.set_state("ready")
        self.outbox.request_health()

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
        self.intake.undeclare()
        if self._token is not None:
            self._token.undeclare()
        self._token = None
        self.ros_intake.undeclare()
        self.outbox.request_health()
        self.loop.drain()
        self.inbox.close()
        predictor = self._threads[1]
        while predictor.is_alive() and time.monotonic() < deadline and not (force and force.is_set()):
            predictor.join(min(0.1, max(0.0, deadline - time.monotonic())))
        drained = not predictor.is_alive()
        if not drained:
            self.loop.abandon()
        # Clouds still queued (drain timed out, or a callback finished after intake stopped) count as dropped.
        self.monitor.discarded([sid for sid, _ in self.inbox.clear()])
        self.outbox.stop()
        self._threads[0].join(max(1.0, deadline - time.monotonic()) if drained else 1.0)
        self.monitor.set_state("stopped")
        self.outbox.publish_health()
        self._close()
        return drained

    def threads_alive(self) -> bool:
        """Whether a worker thread still runs (after a drain timeout: the model is still busy)."""
        return any(thread.is_alive() for thread in self._threads)

    def _abort(self) -> None:
        self.loop.drain()
        self.inbox.close()
        self.outbox.stop()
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
        self.outbox.close()
        if self._session is not None:
            self._session.close()
            self._session = None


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
