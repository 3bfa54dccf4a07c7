"""A dependency-free progress line for long work: items/s, MB/s and ETA on stderr."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """Call `update(n_items, n_bytes)` as work is done; prints at most every `interval_s` seconds."""

    def __init__(
        self,
        label: str,
        total: int | None = None,
        unit: str = "frames",
        stream: TextIO | None = None,
        interval_s: float = 0.5,
        enabled: bool = True,
    ) -> None:
        self.label = label
        self.total = total
        self.unit = unit
        self.stream = stream or sys.stderr
        self.interval_s = interval_s
        self.enabled = enabled
        self.count = 0
        self.nbytes = 0
        self.extra = ""
        self._start = time.monotonic()
        self._last = 0.0
        self._drawn: tuple[int, int, str] | None = None  # what the last line showed (count, bytes, extra)
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())

    @property
    def elapsed(self) -> float:
        """Seconds since the work began."""
        return time.monotonic() - self._start

    def update(self, items: int = 1, nbytes: int = 0, extra: str | None = None) -> None:
        """Count finished work and redraw when the interval has passed."""
        self.count += items
        self.nbytes += nbytes
        if extra is not None:
            self.extra = extra
        now = time.monotonic()
        if now - self._last >= self.interval_s:
            self._last = now
            self._draw(final=False)

    def line(self) -> str:
        """The current progress text (without a line end)."""
        elapsed = max(self.elapsed, 1e-9)
        rate = self.count / elapsed
        parts = [self.label]
        if self.total:
            pct = 100.0 * self.count / self.total
            parts.append(f"{self.count}/{self.total} {self.unit} ({pct:5.1f}%)")
        else:
            parts.append(f"{self.count} {self.unit}")
        parts.append(f"{rate:.1f} {self.unit}/s")
        if self.nbytes:
            parts.append(f"{self.nbytes / elapsed / 1e6:.1f} MB/s")
        if self.total and rate > 0 and self.count < self.total:
            parts.append(f"ETA {format_seconds((self.total - self.count) / rate)}")
        else:
            parts.append(f"elapsed {format_seconds(elapsed)}")
        if self.extra:
            parts.append(self.extra)
        return " | ".join(parts)

    def _draw(self, final: bool) -> None:
        if not self.enabled:
            return
        shown = (self.count, self.nbytes, self.extra)
        if final and not self._tty and shown == self._drawn:
            return  # a log already has this line: the final one would only repeat it
        self._drawn = shown
        text = self.line()
        if self._tty:
            self.stream.write("\r\x1b[2K" + text + ("\n" if final else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def print_above(self, text: str) -> None:
        """`text` as a line of its own: on a terminal the progress line is cleared first and drawn again
        below it, so that a warning does not land in the middle of it."""
        if self._tty and self.enabled and self._drawn is not None:
            self.stream.write("\r\x1b[2K" + text + "\n")
            self._draw(final=False)
        else:
            self.stream.write(text + "\n")
            self.stream.flush()

    def close(self) -> None:
        """Print the final line."""
        self._draw(final=True)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def format_seconds(seconds: float) -> str:
    """12.3 -> '12s', 754 -> '12m34s', 7300 -> '2h01m'."""
    s = round(seconds)
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{(s % 3600) // 60:02d}m"
