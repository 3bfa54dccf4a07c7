"""SIGINT/SIGTERM as a stop event, so live commands finish their files and close their sessions."""

from __future__ import annotations

import json
import signal
import threading
from pathlib import Path
from typing import Any


def stop_on_signals() -> threading.Event:
    """An event that SIGINT or SIGTERM sets (instead of killing the process mid-write)."""
    stop = threading.Event()

    def _handler(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)
    return stop


def write_summary(path: str | None, summary: dict[str, Any]) -> None:
    """Write a command's final figures as JSON (the pipeline reads them); atomically, via a temp file."""
    if not path:
        return
    target = Path(path)
    tmp = target.with_name(target.name + ".tmp")
    tmp.write_text(json.dumps(summary, indent=1, sort_keys=True))
    tmp.replace(target)
