"""The hypervisor's share of this machine's CPU time during a measurement (steal, from /proc/stat).

On a shared virtual machine a run during which the host took much of the cores' time measures the
host, not the code; the benchmarks print that share beside their figures so such runs can be told apart.
"""

from __future__ import annotations

from pathlib import Path

PROC_STAT = Path("/proc/stat")
STEAL_FIELD = 8  # the aggregate "cpu" line: user nice system idle iowait irq softirq steal guest guest_nice


def cpu_jiffies(stat: Path = PROC_STAT) -> tuple[int, int] | None:
    """(stolen, total) clock ticks of all cores since boot; None where /proc/stat has no steal column."""
    try:
        first = stat.read_text().splitlines()[0].split()
    except (OSError, IndexError):
        return None
    if not first or first[0] != "cpu" or len(first) <= STEAL_FIELD:
        return None
    ticks = [int(v) for v in first[1:STEAL_FIELD + 1]]  # guest time is already counted in user
    return ticks[-1], sum(ticks)


class StealMeter:
    """Started at construction; `share()` is the fraction of the cores' time stolen since then."""

    def __init__(self, stat: Path = PROC_STAT) -> None:
        self._stat = stat
        self._start = cpu_jiffies(stat)

    def share(self) -> float | None:
        """Stolen ÷ all ticks since the start (None where unknown or no tick passed)."""
        now = cpu_jiffies(self._stat)
        if self._start is None or now is None or now[1] <= self._start[1]:
            return None
        return (now[0] - self._start[0]) / (now[1] - self._start[1])


def steal_text(share: float | None) -> str:
    """`host steal 2.1 %` (or `host steal unknown`), for a benchmark's line."""
    return "host steal unknown" if share is None else f"host steal {share * 100:.1f} %"
