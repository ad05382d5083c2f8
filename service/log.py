"""The worker's log: plain lines, and lines said once per tag (a flood of bad clouds must not flood the log)."""

from __future__ import annotations

from typing import TextIO


class WorkerLog:
    """Lines to one stream; a closed or broken stream never takes the worker down."""

    def __init__(self, stream: TextIO):
        self.stream = stream
        self._logged: set[str] = set()

    def once(self, tag: str, line: str) -> None:
        """Print line the first time tag is seen."""
        if tag in self._logged:
            return
        self._logged.add(tag)
        self.line(line)

    def line(self, line: str) -> None:
        try:
            print(line, file=self.stream, flush=True)
        except Exception:  # a closed or broken log never takes the worker down
            pass
