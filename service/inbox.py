"""Latest-wins inbox: one bounded queue per sensor that drops its oldest cloud when a newer one arrives.

Perception wants the newest sweep, not a backlog (reference/zenoh.md §1.7: a FIFO let staleness grow to
seconds). ``put`` never blocks beyond a short lock and reports what it displaced so the caller counts it.

``take`` serves sensors fairly: the sensor served longest ago goes first (never-served sensors first, in
order of arrival). Serving oldest arrival first would starve sensors when they outnumber the batch: every
latest-wins replacement resets a cloud's arrival, so the sensors whose clouds land last in each cycle would
never be picked. With S sensors that always have a cloud waiting and batches of B (one cloud per sensor),
least-recently-served order is a round robin: every sensor is served at least once every ceil(S / B)
batches.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

T = TypeVar("T")


class LatestInbox(Generic[T]):
    """Per-sensor bounded queues (depth clouds each, newest kept) with a condition to wait on."""

    def __init__(self, depth: int = 1):
        if depth < 1:
            raise ValueError("depth must be >= 1")
        self.depth = depth
        self._queues: dict[str, deque[tuple[int, T]]] = {}  # (arrival number, item), oldest first
        self._last_served: dict[str, int] = {}  # serve number of each sensor's last take; absent: never
        self._arrivals = itertools.count()
        self._serves = itertools.count()
        self._cond = threading.Condition()
        self._closed = False

    def put(self, sensor_id: str, item: T, on_put: Callable[[T | None], None] | None = None) -> T | None:
        """Queue item for sensor_id; returns the item it displaced (dropped), if any. Never blocks.

        on_put(displaced) runs under the inbox lock, before any taker can see the item (for counting).
        """
        with self._cond:
            queue = self._queues.setdefault(sensor_id, deque())
            dropped = queue.popleft()[1] if len(queue) >= self.depth else None
            queue.append((next(self._arrivals), item))
            if on_put is not None:
                on_put(dropped)
            self._cond.notify()
        return dropped

    def depth_of(self, sensor_id: str) -> int:
        """Number of items waiting for sensor_id."""
        with self._cond:
            return len(self._queues.get(sensor_id, ()))

    def __len__(self) -> int:
        with self._cond:
            return sum(len(q) for q in self._queues.values())

    def take(self, max_items: int, exclude: frozenset[str] | set[str] = frozenset()) -> list[tuple[str, T]]:
        """Remove up to max_items (sensor_id, item) pairs, skipping sensors in exclude, in the fair order.

        Each pick is the sensor with a waiting item that was served longest ago (never-served sensors first,
        ties by the arrival of their oldest waiting item); it yields that sensor's oldest item.
        """
        out: list[tuple[str, T]] = []
        with self._cond:
            while len(out) < max_items:
                heads = [
                    (self._last_served.get(sid, -1), q[0][0], sid)
                    for sid, q in self._queues.items()
                    if q and sid not in exclude
                ]
                if not heads:
                    break
                sid = min(heads)[2]
                self._last_served[sid] = next(self._serves)
                out.append((sid, self._queues[sid].popleft()[1]))
        return out

    def wait(self, timeout_s: float, exclude: frozenset[str] | set[str] = frozenset()) -> bool:
        """Wait until a sensor outside exclude has an item or the inbox is closed; returns whether one has."""

        def ready() -> bool:
            return any(q for sid, q in self._queues.items() if sid not in exclude)

        with self._cond:
            self._cond.wait_for(lambda: self._closed or ready(), timeout=timeout_s)
            return ready()

    def close(self) -> None:
        """Wake every waiter (used when the worker drains)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def clear(self) -> list[tuple[str, T]]:
        """Remove and return everything still queued."""
        return self.take(1 << 30)


def collect_batch(
    inbox: LatestInbox[T], max_batch: int, max_wait_s: float, poll_s: float = 0.1, one_per_sensor: bool = True
) -> list:
    """Micro-batching: wait up to poll_s for a first cloud, then up to max_wait_s for more, up to max_batch.

    With one_per_sensor (the latest-wins default) a batch holds at most one cloud per sensor: a newer cloud
    of a sensor already in the batch stays in the inbox for the next batch (where an even newer one may
    replace it) instead of riding along with its stale predecessor. Returns (sensor_id, item) pairs,
    empty when nothing arrived within poll_s.
    """
    if not inbox.wait(poll_s):
        return []
    batch: list = []
    deadline = time.monotonic() + max_wait_s
    while True:
        if one_per_sensor:
            exclude = {sid for sid, _ in batch}
            for _ in range(max_batch - len(batch)):
                got = inbox.take(1, exclude)
                if not got:
                    break
                batch.extend(got)
                exclude.add(got[0][0])
        else:
            exclude = set()
            batch.extend(inbox.take(max_batch - len(batch)))
        left = deadline - time.monotonic()
        if len(batch) >= max_batch or left <= 0:
            return batch
        if not inbox.wait(left, {sid for sid, _ in batch} if one_per_sensor else frozenset()):
            return batch
