"""SIGINT/SIGTERM/SIGHUP as a stop event, so live commands finish their files and close their sessions;
children that stop when their parent dies."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))



def catchable(*signals: int) -> list[int]:
    """The signals to take over: all but a SIGHUP that is ignored (`nohup unloc record ...` must go on)."""
    hup = getattr(signal, "SIGHUP", None)
    return [sig for sig in signals if not (sig == hup and signal.getsignal(sig) == signal.SIG_IGN)]


PARENT_ENV = "UNLOC_PARENT_PID"
"""Set by `unloc pipeline` for its children: the pid whose death ends them (die_with_parent)."""
PR_SET_PDEATHSIG = 1
ORPHAN_GRACE_S = 8.0
"""How long a child whose parent died may take to stop cleanly before it ends at once."""
ORPHAN_EXIT_CODE = 143  # as a process ended by SIGTERM


def child_environment() -> dict[str, str]:
    """The environment of a child that must not outlive this process (see die_with_parent)."""
    return {**os.environ, PARENT_ENV: str(os.getpid())}


def die_with_parent() -> None:
    """In a child started with child_environment(): SIGTERM (which live commands take as a stop, finishing
    their files) as soon as the parent dies, whatever kills it (SIGKILL included). On Linux the kernel
    sends it (prctl PR_SET_PDEATHSIG); elsewhere a thread watches the parent's pid once a second."""
    text = os.environ.pop(PARENT_ENV, "")
    if not text.isdigit():
        return
    parent = int(text)
    if sys.platform.startswith("linux"):
        import ctypes

        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os.kill(os.getpid(), signal.SIGTERM)
        # A stop that hangs (a session that does not close) must not leave an orphan running: after
        # the grace period the process ends at once; a recording stays readable to its last flush.
        time.sleep(ORPHAN_GRACE_S)
        os._exit(ORPHAN_EXIT_CODE)

    if os.getppid() != parent:  # it died before the prctl took hold
        os.kill(os.getpid(), signal.SIGTERM)
    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


@contextlib.contextmanager
def stop_on_signals() -> Iterator[threading.Event]:
    """An event that SIGINT, SIGTERM or SIGHUP (the terminal closed) sets, instead of killing the process
    mid-write; the previous handlers come back at the end of the block."""
    stop = threading.Event()

    def _handler(signum: int, frame: object) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, _handler) for sig in catchable(*STOP_SIGNALS)}
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def write_summary(path: str | None, summary: dict[str, Any]) -> None:
    """Write a command's final figures as JSON (the pipeline reads them); atomically, via a temp file."""
    if not path:
        return
    target = Path(path)
    tmp = target.with_name(target.name + ".tmp")
    tmp.write_text(json.dumps(summary, indent=1, sort_keys=True))
    tmp.replace(target)
