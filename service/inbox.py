"""Latest-wins inbox: one bounded queue per sensor that drops its oldest cloud when a newer one arrives.

Perception wants the newest sweep, not a backlog (reference/zenoh.md §1.7: a FIFO let staleness grow to
seconds). ``put`` never blocks beyond a short lock and reports what it displaced so the caller counts it.
``take`` serves sensors fairly: the sensors whose waiting cloud arrived first go first.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Generic, TypeVar

T = TypeVar("T")


class LatestInbox(Generic[T]):
    """Per-sensor bounded queues (depth clouds each, newest kept) with a condition to wait on."""

    def __init__(self, depth: int = 1):
        if depth < 1:
            raise ValueError("depth must be >= 1")
        self.depth = depth
        self._queues: dict[str, deque[tuple[int, T]]] = {}
        self._cond = threading.Condition()
        self._closed = False

    def put(self, sensor_id: str, item: T) -> T | None:
        """Queue item for sensor_id; returns the item it displaced (dropped), if any. Never blocks."""
        with self._cond:
            queue = self._queues.setdefault(sensor_id, deque())
            dropped = queue.popleft()[1] if len(queue) >= self.depth else None
            queue.append((time.monotonic_ns(), item))
            self._cond.notify()
        return dropped

    def depth_of(self, sensor_id: str) -> int:
        """Number of items waiting for sensor_id."""
        with self._cond:
            return len(self._queues.get(sensor_id, ()))

    def __len__(self) -> int:
        with self._cond:
            return sum(len(q) for q in self._queues.values())

    def take(self, max_items: int) -> list[tuple[str, T]]:
        """Remove up to max_items (sensor_id, item) pairs, oldest arrival first; never waits."""
        out: list[tuple[str, T]] = []
        with self._cond:
            while len(out) < max_items:
                heads = [(q[0][0], sid) for sid, q in self._queues.items() if q]
                if not heads:
                    break
                _, sid = min(heads)
                out.append((sid, self._queues[sid].popleft()[1]))
        return out

    def wait(self, timeout_s: float) -> bool:
        """Wait until something is queued or the inbox is closed; returns whether items are waiting."""
        with self._cond:
            self._cond.wait_for(lambda: self._closed or any(self._queues.values()), timeout=timeout_s)
            return any(self._queues.values())

    def close(self) -> None:
        """Wake every waiter (used when the worker drains)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def clear(self) -> list[tuple[str, T]]:
        """Remove and return everything still queued."""
        return self.take(1 << 30)


def collect_batch(inbox: LatestInbox[T], max_batch: int, max_wait_s: float, poll_s: float = 0.1) -> list:
    """Micro-batching: wait up to poll_s for a first cloud, then up to max_wait_s for more, up to max_batch.

    Returns a list of (sensor_id, item), empty when nothing arrived within poll_s.
    """
    if not inbox.wait(poll_s):
        return []
    batch = inbox.take(max_batch)
    deadline = time.monotonic() + max_wait_s
    while len(batch) < max_batch:
        left = deadline - time.monotonic()
        if left <= 0 or not inbox.wait(left):
            break
        batch.extend(inbox.take(max_batch - len(batch)))
    return batch
