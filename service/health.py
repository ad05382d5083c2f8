"""Worker health: lifecycle state, per-sensor counters and an Autoware-style processing-time diagnostic.

Counters obey ``received == processed + dropped + rejected + not_owned + queue_depth + in_flight`` at every
instant (all updates happen under one lock), so once the worker is idle ``received == processed + dropped +
rejected + not_owned`` exactly. ``not_owned`` counts clouds skipped undecoded because another worker owned
the sensor (scale-out); it is never mixed with ``dropped`` (latest-wins backpressure). The diagnostic follows ``autoware_lidar_centerpoint``: warn when the last processing
time exceeds ``warn_ms``; error when it has stayed over for longer than ``error_after_ms``.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

from schemas import (
    DiagnosticLevel,
    DiagnosticV1,
    ErrorV1,
    HealthV1,
    ModelInfoV1,
    MountV1,
    SensorStatsV1,
    WorkerState,
)

if TYPE_CHECKING:
    from service.membership import Ownership


@dataclass
class _Counters:
    """Mutable per-sensor counters; only touched under Monitor's lock."""

    key: str
    received: int = 0
    processed: int = 0
    dropped: int = 0
    rejected: int = 0
    not_owned: int = 0
    queued: int = 0
    in_flight: int = 0
    unconfigured: bool = False
    mount: MountV1 | None = None
    last_seq: int | None = None
    last_stamp_ns: int | None = None


class ProcessingDiagnostic:
    """Autoware's processing-time check: ok -> warn (over threshold) -> error (over for a sustained time)."""

    def __init__(self, warn_ms: float, error_after_ms: float):
        self.warn_ms = warn_ms
        self.error_after_ms = error_after_ms
        self.last_ms: float | None = None
        self._over_since_ns: int | None = None
        self.failure: str | None = None

    def update(self, processing_ms: float, now_ns: int | None = None) -> None:
        """Record the processing time of one batch, ms."""
        now_ns = time.monotonic_ns() if now_ns is None else now_ns
        self.last_ms = processing_ms
        self.failure = None
        if processing_ms > self.warn_ms:
            if self._over_since_ns is None:
                self._over_since_ns = now_ns
        else:
            self._over_since_ns = None

    def fail(self, message: str) -> None:
        """Record that the model raised: error until the next successful batch."""
        self.failure = message

    def report(self, now_ns: int | None = None) -> DiagnosticV1:
        """The diagnostic now."""
        now_ns = time.monotonic_ns() if now_ns is None else now_ns
        if self.failure is not None:
            return self._diagnostic("error", f"inference failed: {self.failure}")
        if self._over_since_ns is None or self.last_ms is None:
            return self._diagnostic("ok", "processing time within limit")
        over_ms = (now_ns - self._over_since_ns) / 1e6
        if over_ms > self.error_after_ms:
            text = f"processing over {self.warn_ms:g} ms for {over_ms:.0f} ms (> {self.error_after_ms:g} ms)"
            return self._diagnostic("error", text)
        return self._diagnostic("warn", f"last processing {self.last_ms:.1f} ms > {self.warn_ms:g} ms")

    def _diagnostic(self, level: DiagnosticLevel, message: str) -> DiagnosticV1:
        return DiagnosticV1(
            level=level,
            message=message,
            last_processing_ms=self.last_ms,
            warn_threshold_ms=self.warn_ms,
            error_after_ms=self.error_after_ms,
        )


class Monitor:
    """Thread-safe state of one worker: lifecycle, counters per sensor, diagnostic, last error."""

    def __init__(
        self, worker_id: str, warn_ms: float, error_after_ms: float, max_batch: int, max_wait_ms: float
    ):
        self.worker_id = worker_id
        self.max_batch = max_batch
        self.max_wait_ms = max_wait_ms
        self.diagnostic = ProcessingDiagnostic(warn_ms, error_after_ms)
        self.model: ModelInfoV1 | None = None
        self._state: WorkerState = "starting"
        self._sensors: dict[str, _Counters] = {}
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self.last_error: ErrorV1 | None = None
        self.errors_not_published = 0

    @property
    def state(self) -> WorkerState:
        return self._state

    def set_state(self, state: WorkerState) -> None:
        with self._lock:
            self._state = state

    def num_sensors(self) -> int:
        with self._lock:
            return len(self._sensors)

    def has_sensor(self, sensor_id: str) -> bool:
        with self._lock:
            return sensor_id in self._sensors

    def _get(self, sensor_id: str, key: str) -> _Counters:
        counters = self._sensors.get(sensor_id)
        if counters is None:
            counters = self._sensors[sensor_id] = _Counters(key)
        counters.key = key
        return counters

    def rejected(self, sensor_id: str, key: str, error: ErrorV1 | None, in_flight: bool = False) -> None:
        """A message was refused: on arrival (counted as received now) or by the model (it was in flight).

        error is None only when not even a minimal ErrorV1 could be built (the last resort of the worker).
        """
        with self._lock:
            counters = self._get(sensor_id, key)
            counters.rejected += 1
            if in_flight:
                counters.in_flight -= 1
            else:
                counters.received += 1
            if error is not None:
                self.last_error = error

    def not_owned(self, sensor_id: str, key: str) -> None:
        """A message arrived for a sensor another worker owns; it was skipped before decoding."""
        with self._lock:
            counters = self._get(sensor_id, key)
            counters.received += 1
            counters.not_owned += 1

    def sensor_ids(self) -> tuple[str, ...]:
        """Every sensor seen so far, sorted."""
        with self._lock:
            return tuple(sorted(self._sensors))

    def queued(self, sensor_id: str, key: str, displaced: bool) -> None:
        """A valid cloud arrived and entered the inbox; displaced tells whether it pushed an older one out.

        Call it under the inbox's lock (``LatestInbox.put(on_put=...)``) so a health snapshot never sees a
        cloud taken from the inbox before it was counted as queued.
        """
        with self._lock:
            counters = self._get(sensor_id, key)
            counters.received += 1
            if displaced:
                counters.dropped += 1
            else:
                counters.queued += 1

    def taken(self, sensor_ids: list[str]) -> None:
        """Clouds left the inbox for the model."""
        with self._lock:
            for sid in sensor_ids:
                self._sensors[sid].queued -= 1
                self._sensors[sid].in_flight += 1

    def discarded(self, sensor_ids: list[str]) -> None:
        """Clouds still queued at shutdown were given up: counted as dropped."""
        with self._lock:
            for sid in sensor_ids:
                self._sensors[sid].queued -= 1
                self._sensors[sid].dropped += 1

    def set_mount(self, sensor_id: str, mount: MountV1) -> None:
        """The sensor's mounting state; it is unconfigured (clouds taken as canonical) unless one is applied."""
        with self._lock:
            counters = self._sensors.get(sensor_id)
            if counters is not None:
                counters.mount = mount
                counters.unconfigured = not mount.applied

    def abandon_in_flight(self) -> int:
        """The drain timed out: clouds still in the model are given up, counted as dropped; returns how many."""
        with self._lock:
            total = 0
            for counters in self._sensors.values():
                counters.dropped += counters.in_flight
                total += counters.in_flight
                counters.in_flight = 0
            return total

    def batch_done(self, processing_ms: float) -> None:
        """Feed the diagnostic with the model time of one batch, ms."""
        with self._lock:
            self.diagnostic.update(processing_ms)

    def batch_failed(self, message: str) -> None:
        """The model raised on a batch."""
        with self._lock:
            self.diagnostic.fail(message)

    def processed(self, sensor_id: str, seq: int, stamp_ns: int) -> None:
        """A cloud's detections were published."""
        with self._lock:
            counters = self._sensors[sensor_id]
            counters.in_flight -= 1
            counters.processed += 1
            counters.last_seq = seq
            counters.last_stamp_ns = stamp_ns

    def health(self, ownership: Ownership | None = None) -> HealthV1:
        """The HealthV1 report now; ownership (if given) fills sharding, owned_sensors and members."""
        if ownership is None:
            scale: dict = {}
        else:
            seen = self.sensor_ids()
            scale = dict(
                sharding=ownership.sharding,
                owned_sensors=ownership.owned(seen),
                members=ownership.members(),
            )
        with self._lock:
            sensors = tuple(
                SensorStatsV1(
                    sensor_id=sid,
                    key=c.key,
                    received=c.received,
                    processed=c.processed,
                    dropped=c.dropped,
                    rejected=c.rejected,
                    not_owned=c.not_owned,
                    queue_depth=c.queued,
                    in_flight=c.in_flight,
                    unconfigured=c.unconfigured,
                    mount=c.mount,
                    last_seq=c.last_seq,
                    last_stamp_ns=c.last_stamp_ns,
                )
                for sid, c in sorted(self._sensors.items())
            )
            return HealthV1(
                worker_id=self.worker_id,
                stamp_ns=time.time_ns(),
                state=self._state,
                diagnostic=self.diagnostic.report(),
                uptime_s=time.monotonic() - self._t0,
                model=self.model,
                max_batch=self.max_batch,
                max_wait_ms=self.max_wait_ms,
                sensors=sensors,
                errors_not_published=self.errors_not_published,
                last_error=self.last_error,
                **scale,
            )
