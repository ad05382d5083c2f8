"""Give freed heap memory back to the OS, so a long-running worker's RSS follows its live memory.

Clouds and activations of 100k-point batches are tens of MB each. glibc's malloc raises its mmap threshold
after the first large free, so later large blocks come from the heap, and a freed block in the middle of a
heap is kept: RSS then steps up to a new plateau whenever a batch's blocks land differently (measured in the
30-minute soak: +16% after 23 minutes with nothing live). ``malloc_trim(0)`` releases the free pages of
every arena (madvise). It costs 5-20 ms on a busy box and makes the next batch fault its pages back in, so it runs
only when RSS has stepped up: at most once per ``period_s`` the predictor thread reads RSS between batches (a
/proc read) and trims when it is more than ``slack_bytes`` above the reference level (the first reading, a
working worker's plateau of live plus per-batch memory). A trim right after a trim means the higher level is real
(larger batches, more sensors): the reference moves up to it. Elsewhere than glibc (musl, macOS) there is nothing
to call and ``maybe_trim`` does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import time
from collections.abc import Callable

#: Default RSS growth above the reference that triggers a trim.
DEFAULT_SLACK_BYTES = 16 * 1024 * 1024


def rss_bytes() -> int:
    """Resident set size of this process (Linux /proc/self/statm; 0 where it cannot be read)."""
    try:
        with open("/proc/self/statm", "rb") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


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
    """``maybe_trim()`` checks RSS at most once per ``period_s`` (0: never) and calls malloc_trim(0) when it is more
    than ``slack_bytes`` above the reference level. Not thread-safe: one caller (the predictor thread)."""

    def __init__(
        self,
        period_s: float,
        slack_bytes: int = DEFAULT_SLACK_BYTES,
        rss: Callable[[], int] = rss_bytes,
    ) -> None:
        self.period_s = period_s
        self.slack_bytes = slack_bytes
        self._rss = rss
        self._trim = _load_malloc_trim() if period_s > 0 else None
        self._last = time.monotonic()
        self._reference: int | None = None
        self._trimmed_last_check = False
        self.trims = 0
        self.checks = 0

    @property
    def available(self) -> bool:
        return self._trim is not None

    @property
    def reference_bytes(self) -> int | None:
        """The RSS level growth is measured from (None before the first check)."""
        return self._reference

    def maybe_trim(self, now_s: float | None = None) -> bool:
        """Check RSS if the period has passed since the last check, trim when it grew; True when it trimmed."""
        if self._trim is None:
            return False
        now_s = time.monotonic() if now_s is None else now_s
        if now_s - self._last < self.period_s:
            return False
        self._last = now_s
        self.checks += 1
        rss = self._rss()
        if rss <= 0:  # no /proc: trim on the period, as nothing tells growth
            self._trim(0)
            self.trims += 1
            return True
        if self._reference is None:
            self._reference = rss
        if rss <= self._reference + self.slack_bytes:
            self._trimmed_last_check = False
            return False
        if self._trimmed_last_check:
            # grown again right after a trim: the level is live memory, not freed blocks; measure from it
            self._reference = rss
            self._trimmed_last_check = False
            return False
        self._trim(0)
        self.trims += 1
        self._trimmed_last_check = True
        return True
