"""Typed consumer API of the service: subscribe to ``fsd/detections`` and get validated DetectionsV1.

Imports zenoh, pydantic and ``schemas`` only (never torch or ``fsd``), so a consumer process stays small::

    from service.client import DetectionsClient

    with DetectionsClient(connect=["tcp/127.0.0.1:7447"]) as client:
        for det in client.iter(timeout_s=5.0):  # ends after 5 s without a message
            print(det.sensor_id, det.seq, [(b.label, round(b.score, 2)) for b in det.boxes])

The zenoh callback only appends the raw payload to a bounded queue (docs/ARCHITECTURE.md §4.1: it never blocks);
when the consumer falls behind, the oldest message is dropped (latest wins, as in the worker's inbox)
and counted in ``dropped``. JSON decoding and validation run in the consumer's thread; a payload that
is not a valid DetectionsV1 is skipped and counted in ``invalid`` (``last_invalid`` says why).
``on_detections`` is the callback form: the callback runs on one dispatcher thread, never on zenoh's.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import pydantic
import zenoh

from schemas import DetectionsV1

DEFAULT_KEY = "fsd/detections"
_CLOSED = object()


class DetectionsClient:
    """Subscriber of DetectionsV1 on ``key``; iterate it, or call ``get``; close it (or use ``with``).

    connect: endpoints to connect to (default: ``FSD_CLIENT_CONNECT`` or tcp/127.0.0.1:7447), used
    when no ``session`` is given; a given session is used as is and left open by ``close``.
    max_queue: messages held for a slow consumer before the oldest is dropped (>= 1).
    """

    def __init__(
        self,
        connect: Sequence[str] | None = None,
        *,
        session: zenoh.Session | None = None,
        key: str = DEFAULT_KEY,
        max_queue: int = 64,
    ) -> None:
        if max_queue < 1:
            raise ValueError(f"max_queue must be >= 1, got {max_queue}")
        self.key = key
        self.dropped = 0
        self.invalid = 0
        self.last_invalid: str | None = None
        self._queue: collections.deque[Any] = collections.deque()
        self._max_queue = max_queue
        self._cond = threading.Condition()
        self._closed = False
        self._own_session = session is None
        if session is None:
            from service.settings import load_client_settings
            from service.transport import open_session

            overrides: dict[str, Any] = {"listen": []}
            if connect is not None:
                overrides["connect"] = list(connect)
            session = open_session(load_client_settings(**overrides))
        self._session = session
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:  # zenoh thread: append and return
        payload = sample.payload.to_bytes()
        with self._cond:
            if self._closed:
                return
            if len(self._queue) >= self._max_queue:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append(payload)
            self._cond.notify()

    def get(self, timeout_s: float | None = None) -> DetectionsV1:
        """The next valid DetectionsV1; TimeoutError after ``timeout_s`` (None: wait), EOFError once closed."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            with self._cond:
                while not self._queue:
                    if self._closed:
                        raise EOFError("DetectionsClient is closed")
                    left = None if deadline is None else deadline - time.monotonic()
                    if left is not None and left <= 0:
                        raise TimeoutError(f"no DetectionsV1 on {self.key} within {timeout_s} s")
                    self._cond.wait(left)
                payload = self._queue.popleft()
            if payload is _CLOSED:
                raise EOFError("DetectionsClient is closed")
            try:
                return DetectionsV1.model_validate_json(payload)
            except pydantic.ValidationError as exc:
                with self._cond:
                    self.invalid += 1
                    self.last_invalid = str(exc).splitlines()[0] + f" ({exc.error_count()} errors)"

    def iter(self, timeout_s: float | None = None) -> Iterator[DetectionsV1]:
        """Yield DetectionsV1 until closed, or until ``timeout_s`` passes without one (None: no limit)."""
        while True:
            try:
                yield self.get(timeout_s)
            except (TimeoutError, EOFError):
                return

    def __iter__(self) -> Iterator[DetectionsV1]:
        return self.iter()

    def close(self) -> None:
        """Stop receiving and wake every waiting ``get``; closes the session only if this client opened it."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._queue.append(_CLOSED)
            self._cond.notify_all()
        try:
            self._sub.undeclare()
        finally:
            if self._own_session:
                self._session.close()

    def __enter__(self) -> DetectionsClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class DetectionsCallback:
    """Handle of ``on_detections``: ``close()`` stops the subscription and joins the dispatcher thread."""

    def __init__(self, client: DetectionsClient, callback: Callable[[DetectionsV1], object]) -> None:
        self.client = client
        self.errors = 0  # exceptions the callback raised (each is swallowed; the stream goes on)
        self._callback = callback
        self._thread = threading.Thread(target=self._run, name="fsd-detections-callback", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        for det in self.client:
            try:
                self._callback(det)
            except Exception:  # noqa: BLE001 - a consumer's bug must not end the subscription
                self.errors += 1

    def close(self, timeout_s: float = 5.0) -> None:
        self.client.close()
        self._thread.join(timeout_s)

    def __enter__(self) -> DetectionsCallback:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def on_detections(
    callback: Callable[[DetectionsV1], object],
    connect: Sequence[str] | None = None,
    *,
    session: zenoh.Session | None = None,
    key: str = DEFAULT_KEY,
    max_queue: int = 64,
) -> DetectionsCallback:
    """Call ``callback(DetectionsV1)`` for each message, on a dispatcher thread; returns the handle."""
    return DetectionsCallback(
        DetectionsClient(connect, session=session, key=key, max_queue=max_queue), callback
    )
