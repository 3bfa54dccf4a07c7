"""Decoded frames handed from the decoder processes to the writer through files in shared memory.

Sending megabytes of message bytes through the process pool's pipe costs the writing process a
kernel copy, a pickle copy and many wake-ups per frame; a file in `/dev/shm` costs the decoder one
write and the writer a mapping. The writer unlinks each file as soon as it has mapped it, removes its
spool folder when it stops, and sweeps the folders of converters that died; where there is no
writable `/dev/shm`, or a write fails (a full tmpfs), results go through the pipe as before.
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
STALE_S = 600.0
"""A dead converter's folder is swept once untouched this long: a live one changes it every few ms, and
its process may just be invisible from here (another PID namespace sharing /dev/shm)."""
_names = itertools.count()


@dataclass(frozen=True)
class Spooled:
    """A task's results with every message's bytes replaced by (offset, length) in one spool file."""

    path: str
    results: list[Any]


def make_spool_dir() -> str | None:
    """A fresh spool folder for this converter, after sweeping those of dead ones; None without /dev/shm."""
    if not (SHM_ROOT.is_dir() and os.access(SHM_ROOT, os.W_OK)):
        return None
    sweep_stale(SHM_ROOT)
    try:
        return tempfile.mkdtemp(prefix=f"{PREFIX}{os.getpid()}-", dir=SHM_ROOT)
    except OSError:
        return None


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


def spool(results: list[Any], spool_dir: str) -> Spooled | list[Any]:
    """In a decoder: write the messages' bytes to one file; the results unchanged if that fails."""
    path = os.path.join(spool_dir, f"{os.getpid()}-{next(_names)}")
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600)
    except OSError:
        return results
    try:
        with os.fdopen(fd, "wb", buffering=0) as f:

            def write(data: Any) -> tuple[int, int]:
                start = f.tell()
                view = memoryview(data)
                while view:
                    view = view[f.write(view) :]
                return start, len(data)

            refs = _map_data(results, write)
    except OSError:
        with contextlib.suppress(OSError):
            os.unlink(path)
        return results
    return Spooled(path, refs)


def unspool(item: Spooled | list[Any]) -> list[Any]:
    """In the writer: the results with each message's bytes as a view into the mapped spool file."""
    if not isinstance(item, Spooled):
        return item
    try:
        with open(item.path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            flags = mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0)  # one fault-in, not one per page
            mapped = mmap.mmap(f.fileno(), size, flags=flags, prot=mmap.PROT_READ) if size else b""
    finally:
        with contextlib.suppress(OSError):
            os.unlink(item.path)  # the mapping keeps the pages until the views are dropped
    view = memoryview(mapped)
    return _map_data(item.results, lambda ref: view[ref[0] : ref[0] + ref[1]])
