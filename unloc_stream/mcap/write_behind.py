"""A file written by a thread of its own, so that building the next MCAP chunk overlaps writing the last.

A converter's writing process spends about a quarter of its time in `write()` (copying each chunk into
the page cache); the copy releases the GIL, so on a thread it runs on the second core while the main
thread goes on. Bytes are written in the order given; a failed write is raised, as the OSError it
was, from the next call.
"""

from __future__ import annotations

import os
import threading
from collections import deque

DEFAULT_MAX_PENDING = 16 << 20
"""Bytes that may wait for the thread before `write` blocks: a few chunks, a bounded amount of memory."""


class WriteBehindFile:
    """A binary file opened for writing whose `write` queues the bytes and returns at once.

    `tell` counts what was given; `flush` does not wait (the mcap Writer flushes after every chunk);
    `drain` waits until the operating system has everything; `close` drains, then closes the file.
    """

    def __init__(self, path: str | os.PathLike[str], max_pending: int = DEFAULT_MAX_PENDING) -> None:
        self._raw = open(path, "xb", buffering=0)  # noqa: SIM115 - closed by close(); never another's file
        self._max_pending = int(max_pending)
        self._queue: deque[bytes] = deque()
        self._pending = 0
        self._position = 0
        self._error: OSError | None = None
        self._closing = False
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._run, name=f"write-behind:{os.fspath(path)}", daemon=True)
        self._thread.start()

    def write(self, data: bytes | bytearray | memoryview) -> int:
        """Queue `data` (copied unless it is already immutable bytes); blocks while too much waits."""
        chunk = data if type(data) is bytes else bytes(data)
        n = len(chunk)
        with self._cond:
            self._raise_failure()
            while self._pending and self._pending + n > self._max_pending and self._error is None:
                self._cond.wait()
            self._raise_failure()
            if self._closing:
                raise ValueError("write to a closed WriteBehindFile")
            self._queue.append(chunk)
            self._pending += n
            self._position += n
            self._cond.notify_all()
        return n

    def tell(self) -> int:
        """Bytes given so far (the file's length once drained)."""
        return self._position

    def flush(self) -> None:
        """Raise a failed write's error, if any; the bytes themselves are on their way already."""
        with self._cond:
            self._raise_failure()

    def drain(self) -> None:
        """Wait until every queued byte has been written to the file."""
        with self._cond:
            while self._pending and self._error is None:
                self._cond.wait()
            self._raise_failure()

    def fileno(self) -> int:
        """The descriptor (for fsync: what is still queued is not covered; drain first)."""
        return self._raw.fileno()

    def close(self) -> None:
        """Drain and close; the error of a failed write is raised after the file is closed."""
        if self._raw.closed:
            return
        try:
            self.drain()
        finally:
            with self._cond:
                self._closing = True
                self._cond.notify_all()
            self._thread.join()
            self._raw.close()

    @property
    def closed(self) -> bool:
        """True once close() has run."""
        return self._raw.closed

    def _raise_failure(self) -> None:
        if self._error is not None:
            raise self._error

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._closing:
                    self._cond.wait()
                if not self._queue:
                    return
                chunk = self._queue.popleft()
            try:
                view = memoryview(chunk)
                while view:
                    view = view[self._raw.write(view) :]
            except OSError as exc:
                with self._cond:
                    self._error = exc
                    self._queue.clear()
                    self._pending = 0
                    self._cond.notify_all()
                return
            with self._cond:
                self._pending -= len(chunk)
                self._cond.notify_all()
