"""Put live messages back in log-time order before they are written.

Messages reach a recorder in arrival order, which is not their log-time order: an estimate carries the
time of the frame it was made from and arrives after newer frames of other sensors. Holding each
message `hold_s` and releasing the earliest log time first writes the file in order whenever nothing
arrives later than that; the writer starts a new chunk for anything later still, so within a chunk log
times never go back.
"""

from __future__ import annotations

import heapq
import itertools
import time
from typing import Any

DEFAULT_HOLD_S = 1.0
"""How long a message waits for earlier ones: longer than a worker's frame -> estimate latency here."""


class LogTimeOrder:
    """A hold queue keyed by log time: `push` on arrival, `due` gives what has waited long enough."""

    def __init__(self, hold_s: float = DEFAULT_HOLD_S) -> None:
        if hold_s < 0:
            raise ValueError(f"hold_s must be >= 0, got {hold_s}")
        self.hold_s = float(hold_s)
        self._heap: list[tuple[int, int, float, Any]] = []
        self._tie = itertools.count()

    def __len__(self) -> int:
        return len(self._heap)

    def push(self, log_time_ns: int, item: Any, now: float | None = None) -> None:
        """Hold `item` (arrived `now`, monotonic seconds)."""
        arrived = time.monotonic() if now is None else now
        heapq.heappush(self._heap, (int(log_time_ns), next(self._tie), arrived, item))

    def due(self, now: float | None = None) -> list[Any]:
        """The held items, earliest log time first, for as long as the earliest has waited `hold_s`."""
        now = time.monotonic() if now is None else now
        out = []
        while self._heap and now - self._heap[0][2] >= self.hold_s:
            out.append(heapq.heappop(self._heap)[3])
        return out

    def drain(self) -> list[Any]:
        """Everything held, earliest log time first (at the end of a recording)."""
        out = [entry[3] for entry in sorted(self._heap)]
        self._heap.clear()
        return out
