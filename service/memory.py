"""Give freed heap memory back to the OS, so a long-running worker's RSS follows its live memory.

Clouds and activations of 100k-point batches are tens of MB each. glibc's malloc raises its mmap threshold
after the first large free, so later large blocks come from the heap, and a freed block in the middle of a
heap is kept: RSS then steps up to a new plateau whenever a batch's blocks land differently (measured in the
30-minute soak: +16% after 23 minutes with nothing live). ``malloc_trim(0)`` releases the free pages of
every arena (madvise), a few ms on the predictor thread when it is idle (at most once per ``period_s``) or,
under continuous load, between batches at most once per ``busy_period_s``. Elsewhere than
glibc (musl, macOS) there is nothing to call and ``trim`` does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import time
from collections.abc import Callable


def _load_malloc_trim() -> Callable[[int], int] | None:
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        libc = ctypes.CDLL(name)
        trim = libc.malloc_trim  # glibc only
    except (OSError, AttributeError):
        return None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return trim


class HeapTrimmer:
    """``maybe_trim()`` calls malloc_trim(0) at most once per ``period_s`` while the worker is idle, and at
    most once per ``busy_period_s`` between batches under load (0: never). Not thread-safe: one caller (the
    predictor thread).

    A trim takes milliseconds (5-10 ms after a 100k-point batch on the 2-core box), and a cloud that
    arrives meanwhile waits for it: trimming after every batch once a second put that wait in the path of
    every cloud of a 1 Hz closed loop (service overhead p50 13.6 ms against 4.5 ms without trims). So
    trims happen when no cloud has come for the predictor's poll interval, and under continuous load only
    every ``busy_period_s`` (RSS still follows live memory, one cloud in hundreds waits).
    """

    def __init__(self, period_s: float, busy_period_s: float = 30.0) -> None:
        self.period_s = period_s
        self.busy_period_s = max(busy_period_s, period_s)
        self._trim = _load_malloc_trim() if period_s > 0 else None
        self._last = time.monotonic()
        self.trims = 0

    @property
    def available(self) -> bool:
        return self._trim is not None

    def maybe_trim(self, now_s: float | None = None, idle: bool = False) -> bool:
        """Trim if the period (idle: period_s; between batches: busy_period_s) has passed since the last
        trim; True when it trimmed."""
        if self._trim is None:
            return False
        now_s = time.monotonic() if now_s is None else now_s
        if now_s - self._last < (self.period_s if idle else self.busy_period_s):
            return False
        self._trim(0)
        self._last = now_s
        self.trims += 1
        return True
