"""Give freed heap memory back to the OS, so a long-running worker's RSS follows its live memory.

Clouds and activations of 100k-point batches are tens of MB each. glibc's malloc raises its mmap threshold
after the first large free, so later large blocks come from the heap, and a freed block in the middle of a
heap is kept: RSS then steps up to a new plateau whenever a batch's blocks land differently (measured in the
30-minute soak: +16% after 23 minutes with nothing live). ``malloc_trim(0)`` releases the free pages of
every arena (madvise), at most once per ``period_s``, requested by the predictor thread between batches. Elsewhere
than glibc (musl, macOS) there is nothing to call and ``trim`` does nothing.

A trim after a 100k-point batch takes 5-10 ms on the 2-core box. Run on the predictor thread it sat between
publishing one cloud's detections and taking the next cloud, so with the default 1 s period about every other
frame of the closed-loop benchmark waited for it (benchmarks/bench_service.py --parts overhead, loaded box:
service overhead p50 5.96 ms, 3.02 ms with trimming off; issue 15). The worker therefore uses ``background=True``:
the predictor thread only asks, and a daemon thread calls malloc_trim (ctypes releases the GIL) while the
predictor goes back to its inbox.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import threading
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
    """``maybe_trim()`` calls malloc_trim(0) at most once per ``period_s`` (0: never). ``maybe_trim`` has one
    caller (the predictor thread); with ``background`` the trim runs on a daemon thread of its own (started
    on the first request, stopped by ``close``) and ``maybe_trim`` only hands it the request."""

    def __init__(self, period_s: float, background: bool = False) -> None:
        self.period_s = period_s
        self.background = background
        self._trim = _load_malloc_trim() if period_s > 0 else None
        self._last = time.monotonic()
        self.trims = 0  # trims done
        self._requested = 0  # trims asked for (background)
        self._cond = threading.Condition()
        self._closed = False
        self._thread: threading.Thread | None = None

    @property
    def available(self) -> bool:
        return self._trim is not None

    def maybe_trim(self, now_s: float | None = None) -> bool:
        """Trim if the period has passed since the last trim; True when it trimmed (background: asked for one).

        A request while the previous background trim still runs is merged into it (one trim, not two).
        """
        if self._trim is None or self._closed:
            return False
        now_s = time.monotonic() if now_s is None else now_s
        if now_s - self._last < self.period_s:
            return False
        self._last = now_s
        if not self.background:
            self._trim(0)
            self.trims += 1
            return True
        with self._cond:
            if self._thread is None:
                self._thread = threading.Thread(target=self._loop, name="fsd-heap-trim", daemon=True)
                self._thread.start()
            self._requested = self.trims + 1  # at most one pending trim
            self._cond.notify_all()
        return True

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait until every requested background trim has run; returns whether they have."""
        with self._cond:
            return self._cond.wait_for(lambda: self.trims >= self._requested, timeout=timeout_s)

    def close(self, timeout_s: float = 1.0) -> None:
        """No trims after this; stops the background thread (a trim in progress finishes first)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
            thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)

    def _loop(self) -> None:
        trim = self._trim
        if trim is None:  # never: the thread starts only when malloc_trim was found
            return
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._closed or self._requested > self.trims)
                if self._closed:
                    self._requested = self.trims
                    self._cond.notify_all()
                    return
            trim(0)  # outside the lock: maybe_trim never waits for a trim
            with self._cond:
                self.trims += 1
                self._cond.notify_all()
