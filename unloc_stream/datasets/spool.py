"""Decoded frames handed from the decoder processes to the writer through files in shared memory.

Sending megabytes of message bytes through the process pool's pipe costs the writing process a
kernel copy, a pickle copy and many wake-ups per frame; a file in `/dev/shm` costs the decoder one
write and the writer a mapping. Files are reused: once the writer has dropped every view into a
file's mapping it moves the file to `free/`, and a decoder overwrites it in place, which costs
less than writing a fresh one (tmpfs allocates no pages). The writer removes its spool folder when it
stops and sweeps the folders of converters that died; where there is no writable `/dev/shm`, or a
write fails (a full tmpfs), results go through the pipe as before.
"""

from __future__ import annotations

import contextlib
import itertools
import mmap
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

SHM_ROOT = Path("/dev/shm")
PREFIX = "unloc-convert-"
FREE = "free"
"""The subfolder of files the writer has finished with, for decoders to overwrite."""
MAX_FREE = 16
STALE_S = 600.0
"""A dead converter's folder is swept once untouched this long: a live one changes it every few ms, and
its process may just be invisible from here (another PID namespace sharing /dev/shm)."""
_names = itertools.count()


@dataclass(frozen=True)
class Spooled:
    """A task's results with every message's bytes replaced by (offset, length) in the first `size`
    bytes of one spool file (a reused file may be longer)."""

    path: str
    size: int
    results: list[Any]


def make_spool_dir() -> str | None:
    """A fresh spool folder for this converter, after sweeping those of dead ones; None without /dev/shm."""
    if not (SHM_ROOT.is_dir() and os.access(SHM_ROOT, os.W_OK)):
        return None
    sweep_stale(SHM_ROOT)
    try:
        folder = tempfile.mkdtemp(prefix=f"{PREFIX}{os.getpid()}-", dir=SHM_ROOT)
        os.mkdir(os.path.join(folder, FREE))
    except OSError:
        return None
    return folder


def sweep_stale(root: Path) -> None:
    """Remove the spool folders of converters that were killed before cleaning up.

    A folder goes when its process no longer runs and nothing has changed in it for STALE_S.
    """
    now = time.time()
    for d in root.glob(f"{PREFIX}*-*"):
        pid = d.name[len(PREFIX) :].split("-", 1)[0]
        try:
            idle = now - d.stat().st_mtime
        except OSError:
            continue
        if pid.isdigit() and idle > STALE_S and not _alive(int(pid)):
            shutil.rmtree(d, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        pass
    return True


def _map_data(results: list[Any], fn: Callable[[Any], Any]) -> list[Any]:
    """The results with `fn` applied to each message's data, in order; Skipped frames (no messages) as
    they are."""
    out = []
    for res in results:
        msgs = getattr(res, "messages", None)
        if msgs is not None:
            res = replace(res, messages=[(t, s, fn(d), lt) for t, s, d, lt in msgs])
        out.append(res)
    return out


def _claim(spool_dir: str) -> tuple[int, str]:
    """A free file taken back into use (the rename is atomic: one decoder wins it), else a new one."""
    free = os.path.join(spool_dir, FREE)
    with contextlib.suppress(OSError):
        for name in os.listdir(free):
            path = os.path.join(spool_dir, name)
            try:
                os.rename(os.path.join(free, name), path)
                return os.open(path, os.O_WRONLY), path
            except OSError:
                continue
    path = os.path.join(spool_dir, f"{os.getpid()}-{next(_names)}")
    return os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600), path


def spool(results: list[Any], spool_dir: str) -> Spooled | list[Any]:
    """In a decoder: write the messages' bytes to one file; the results unchanged if that fails."""
    try:
        fd, path = _claim(spool_dir)
    except OSError:
        return results
    try:
        with os.fdopen(fd, "wb", buffering=0) as f:

            def write(data: Any) -> tuple[int, int]:
                start = f.tell()
                for part in data if isinstance(data, tuple) else (data,):
                    view = memoryview(part).cast("B")
                    while view:
                        view = view[f.write(view) :]
                return start, f.tell() - start

            refs = _map_data(results, write)
            size = f.tell()
    except OSError:
        with contextlib.suppress(OSError):
            os.unlink(path)
        return results
    return Spooled(path, size, refs)


class Unspooler:
    """In the writer: results with each message's bytes as a view into the mapped spool file; files
    whose views are all gone go to `free/` for the decoders to reuse."""

    def __init__(self) -> None:
        self._held: list[tuple[str, mmap.mmap]] = []

    def take(self, item: Spooled | list[Any]) -> list[Any]:
        """The results of one task (those that came through the pipe as they are)."""
        self.recycle()
        if not isinstance(item, Spooled):
            return item
        if not item.size:  # nothing to map: every message of the task is empty
            self._release(item.path)
            return _map_data(item.results, lambda ref: b"")
        try:
            with open(item.path, "rb") as f:
                flags = mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0)  # one fault-in, not one per page
                mapped = mmap.mmap(f.fileno(), item.size, flags=flags, prot=mmap.PROT_READ)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(item.path)
            raise
        self._held.append((item.path, mapped))
        view = memoryview(mapped)
        return _map_data(item.results, lambda ref: view[ref[0] : ref[0] + ref[1]])

    def recycle(self) -> None:
        """Free the files no message refers to any more (closing a mapping with views alive fails)."""
        held = []
        for path, mapped in self._held:
            try:
                mapped.close()
            except BufferError:
                held.append((path, mapped))
                continue
            self._release(path)
        self._held = held

    @staticmethod
    def _release(path: str) -> None:
        folder, name = os.path.split(path)
        free = os.path.join(folder, FREE)
        try:
            if len(os.listdir(free)) < MAX_FREE:
                os.rename(path, os.path.join(free, name))
                return
        except OSError:
            pass
        with contextlib.suppress(OSError):
            os.unlink(path)
