"""Frame decoding in spawn worker processes, with results handed back in the input order.

A decoder is a function `decode_<kind>(SourceFrame) -> DecodeResult` in a dataset module; the worker
imports it by its `module:function` name, so adding a dataset needs no change here. At most `window`
frames are in flight, so memory stays bounded however long the drive is. The files of the frames in
flight are announced to the kernel (`read_ahead`), so that the disk reads them while earlier frames
decode: from a cold page cache a KITTI conversion otherwise waits for every file in turn.
"""

from __future__ import annotations

import contextlib
import importlib
import multiprocessing
import os
import shutil
import signal
import stat
import threading
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from functools import cache
from typing import Any

import numpy as np
from google.protobuf.message import Message as ProtobufMessage

from unloc_stream.datasets import heap, spool
from unloc_stream.errors import FormatError, InputError, UnlocError
from unloc_stream.mcap import foxglove_msgs as fm

Data = bytes | np.ndarray | tuple[bytes | memoryview, ...]
"""A serialized message: its bytes (or a uint8 array of them, `read_into_message`), or parts whose
concatenation they are (`fm.serialized_parts`)."""


@dataclass
class DecodeResult:
    """Serialized messages made from one source frame, and how many bytes were read for it."""

    bytes_in: int
    messages: list[tuple[str, str, Data, int]] = field(default_factory=list)
    warnings: list[tuple[str, str]] = field(default_factory=list)
    """(kind, text) of warnings the writer gives on stderr once per conversion for each kind: a decoder
    process cannot tell whether another has already warned."""

    def warn_once(self, kind: str, text: str) -> None:
        """Ask the writer to warn `text` unless it has already warned of `kind` in this conversion."""
        self.warnings.append((kind, text))

    def add(self, topic: str, schema: str, message: ProtobufMessage, log_time_ns: int) -> None:
        """Append a Foxglove protobuf message, serialized here (in the worker)."""
        self.messages.append((topic, schema, message.SerializeToString(), int(log_time_ns)))

    def add_with_data(
        self, topic: str, schema: str, message: ProtobufMessage, data: Any, log_time_ns: int
    ) -> None:
        """Append a message whose large `data` field is given apart and kept as serialized parts, so
        the bytes are copied only where they go (the spool file), not into and out of the message."""
        self.messages.append((topic, schema, fm.serialized_parts(message, data), int(log_time_ns)))

    def joined(self) -> DecodeResult:
        """The same result with every message in one piece (to pickle it or hand it to a writer)."""
        self.messages = [
            (t, s, b"".join(d) if isinstance(d, tuple) else d, lt) for t, s, d, lt in self.messages
        ]
        return self


def point_cloud_result(frame: Any, points: np.ndarray, bytes_in: int) -> DecodeResult:
    """The one PointCloud message of a LiDAR source frame (points: a structured array)."""
    out = DecodeResult(bytes_in)
    msg, data = fm.point_cloud_split(points, frame.timestamp_ns, frame.frame_id)
    out.add_with_data(frame.topic, fm.POINT_CLOUD, msg, data, frame.timestamp_ns)
    return out


@dataclass(frozen=True)
class Skipped:
    """A frame that failed to decode under --skip-bad: the one-line reason."""

    reason: str


def open_regular(path: str | os.PathLike[str]) -> Any:
    """A regular file opened for reading (unbuffered); UnlocError naming it when it is anything else.

    The open never waits (O_NONBLOCK: a FIFO would wait for a writer), and what it opened is checked
    before a byte is read: a FIFO, a device (a symbolic link to /dev/zero reads forever), a socket or a
    folder is refused."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise InputError(f"{path}: {file_kind(mode)}, not a regular file (the converter reads regular "
                             f"files only)")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb", buffering=0)
    except BaseException:
        os.close(fd)
        raise


def file_kind(mode: int) -> str:
    """What a st_mode is, in words: `a FIFO`, `a character device`, ..."""
    for test, name in ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket"), (stat.S_ISREG, "a regular file")):
        if test(mode):
            return name
    return "not a file"


def read_bytes(path: str | os.PathLike[str]) -> bytes:
    """The whole of a regular file; UnlocError naming it when it cannot be read or is no regular file."""
    with open_regular(path) as f:
        try:
            return f.readall()
        except OSError as exc:
            raise InputError(f"{path}: cannot read: {exc.strerror or exc}") from None


def read_into_message(path: str, message_for: Callable[[int], ProtobufMessage]) -> tuple[np.ndarray, int]:
    """The serialization of a message whose `data` field is the whole file at `path`, as a uint8 array,
    the file read straight into its place (no copy of its bytes beyond the read), and the file's size.

    The message is `message_for(file size)`, with `data` empty; it may raise to reject the size."""
    try:
        with open_regular(path) as f:
            size = os.fstat(f.fileno()).st_size
            head, tail = fm.serialized_around(message_for(size), size)
            out = np.empty(len(head) + size + len(tail), dtype=np.uint8)
            view = memoryview(out)
            view[: len(head)] = head
            end = len(head) + size
            got = len(head)
            while got < end:
                n = f.readinto(view[got:end])
                if not n:
                    at = got - len(head)
                    raise FormatError(f"{path}: byte {at}: file ended early (it had {size} bytes)")
                got += n
            view[end:] = tail
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return out, size


READ_AHEAD_FRAMES = 8
"""Frames whose files are announced ahead of the one decoding when decoding in the writing process."""


def read_ahead(path: str) -> None:
    """Ask the kernel to start reading `path` into the page cache (returns at once; errors come later).

    A no-op where the system has no `posix_fadvise` (macOS, Windows).
    """
    if not hasattr(os, "posix_fadvise"):
        return
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)  # never waits (a FIFO); the decoder refuses it
    except OSError:
        return  # the decoder's own read reports a missing or unreadable file, with its name
    try:
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_WILLNEED)
    except OSError:
        pass
    finally:
        os.close(fd)


def _announced(frames: Iterable[Any], ahead: int) -> Iterator[Any]:
    """`frames` unchanged, each one's file announced `ahead` frames before it is yielded."""
    queue: deque[Any] = deque()
    for f in frames:
        read_ahead(f.path)
        queue.append(f)
        if len(queue) > ahead:
            yield queue.popleft()
    yield from queue


@cache
def _decoder(name: str) -> Callable[[Any], DecodeResult]:
    module, _, func = name.partition(":")
    return getattr(importlib.import_module(module), func)


def decode_frame(frame: Any, skip_bad: bool) -> DecodeResult | Skipped:
    """Run the frame's decoder; under skip_bad a bad frame becomes a Skipped record."""
    try:
        return _decoder(frame.decoder)(frame)
    except UnlocError as exc:
        if skip_bad:
            return Skipped(str(exc))
        raise


def _joined(result: DecodeResult | Skipped) -> DecodeResult | Skipped:
    return result.joined() if isinstance(result, DecodeResult) else result


def _worker_start() -> None:
    """A decoder process ignores Ctrl-C, which the terminal sends to every process of the command: the
    converter reacts and stops its workers (each worker's own KeyboardInterrupt printed a traceback).
    SIGTERM keeps its default, so the pool can still end its workers (it terminates them when one died)."""
    # Started inside `_sigint_held`, the process has had SIGINT blocked from its first instruction, so a
    # Ctrl-C while it imports is pending: ignoring SIGINT discards it, and then it can be unblocked.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    heap.retain_freed_memory()


@contextlib.contextmanager
def _sigint_held() -> Iterator[None]:
    """Hold SIGINT back while inside, and deliver it on leaving if one came.

    Processes started inside begin with SIGINT blocked (the signal mask survives fork and exec; a Python
    handler does not), so that a Ctrl-C while a decoder still imports prints nothing there;
    `_worker_start` then ignores it. In this process a SIGINT that arrives inside is kept pending
    (this thread blocks it) or recorded (the handler is swapped, should another thread take it), and raised
    again on leaving: the pool is never left half-changed by a KeyboardInterrupt, and none is lost.
    """
    if not hasattr(signal, "pthread_sigmask") or signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        yield  # nothing to hold back; started processes inherit the ignored SIGINT
        return
    main = threading.current_thread() is threading.main_thread()
    before = signal.getsignal(signal.SIGINT) if main else None
    came: list[int] = []
    if before is not None:  # None: not set from Python, so it cannot be put back
        signal.signal(signal.SIGINT, lambda signum, _frame: came.append(signum))
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)  # a pending SIGINT runs the recording handler here
        if before is not None:
            signal.signal(signal.SIGINT, before)
            if came:
                signal.raise_signal(signal.SIGINT)  # as if it came now: KeyboardInterrupt, by default


def _decode_chunk(frames: list[Any], skip_bad: bool, spool_dir: str | None) -> Any:
    results = [decode_frame(f, skip_bad) for f in frames]
    spooled = None if spool_dir is None else spool.spool(results, spool_dir)
    return spooled if isinstance(spooled, spool.Spooled) else [_joined(r) for r in results]


class _OrderedPool:
    """Results of frames decoded in spawn processes, in input order, at most `window` in flight."""

    def __init__(
        self, frames: Iterable[Any], jobs: int, skip_bad: bool, window: int, chunk: int, use_spool: bool
    ) -> None:
        self._source = iter(frames)
        self._skip_bad = skip_bad
        self._chunk = max(1, chunk)
        self._ready: deque[DecodeResult | Skipped] = deque()
        self._pending: deque[Future] = deque()
        self._spool_dir = spool.make_spool_dir() if use_spool else None
        self._unspooler = spool.Unspooler()
        self._pool = ProcessPoolExecutor(
            max_workers=jobs,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_worker_start,
        )
        try:
            for _ in range(max(1, window // self._chunk)):
                if not self._submit():
                    break
        except BaseException:
            self.close()
            raise

    def _submit(self) -> bool:
        work = []
        for f in self._source:
            work.append(f)
            if len(work) >= self._chunk:
                break
        if work:
            # With spawn a submit may start a worker (one at most, until all `jobs` run): held for every
            # submit, which costs a few µs per task, rather than guessed from the pool's private state.
            with _sigint_held():
                self._pending.append(self._pool.submit(_decode_chunk, work, self._skip_bad, self._spool_dir))
        return bool(work)

    def __iter__(self) -> _OrderedPool:
        return self

    def __next__(self) -> DecodeResult | Skipped:
        if not self._ready:
            if not self._pending:
                self.close()
                raise StopIteration
            try:
                self._ready.extend(self._unspooler.take(self._pending.popleft().result()))
                self._submit()
            except BrokenProcessPool:  # a decoder process was killed (out of memory, a signal) or crashed
                self.close()
                raise UnlocError("a decoder process died before finishing its frames (killed, out of memory, "
                                 "or a crash); try --jobs 0 to decode in the writing process") from None
            except BaseException:
                self.close()
                raise
        return self._ready.popleft()

    def close(self) -> None:
        """Cancel what has not started, wait for the workers to exit and remove the spool folder."""
        self._pending.clear()
        self._pool.shutdown(wait=True, cancel_futures=True)
        if self._spool_dir is not None:
            shutil.rmtree(self._spool_dir, ignore_errors=True)


def decode_ordered(
    frames: Iterable[Any], jobs: int, skip_bad: bool, window: int = 16, chunk: int = 1, use_spool: bool = True
) -> Iterator[DecodeResult | Skipped]:
    """Decode frames in `jobs` spawn processes (in this process when jobs is 0), yielding in order.

    With processes, the workers start and receive the first `window` frames at once, before the caller
    asks for a result, so their start-up overlaps whatever the caller does next; `close()` stops them.
    With `use_spool` the messages' bytes come back through files in /dev/shm (`spool.py`), not the pipe.
    """
    if jobs <= 0:
        return (_joined(decode_frame(f, skip_bad)) for f in _announced(frames, READ_AHEAD_FRAMES))
    # The pool's window is the look-ahead there: a file is announced as its frame is handed out.
    return _OrderedPool(_announced(frames, 0), jobs, skip_bad, window, chunk, use_spool)
