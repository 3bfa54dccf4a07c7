"""Record Zenoh traffic under a prefix to MCAP: the payload bytes and the attachment's times unchanged.

Samples are queued by the Zenoh callback and written by the caller's thread, so the network thread never
waits on the disk. A topic's schema comes from the publisher's schema queryable the first time the topic
is seen; messages wait (in order) until it is known.
"""

from __future__ import annotations

import contextlib
import queue
import sys
import threading
import time
from collections import defaultdict, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from unloc_stream.errors import UnlocError
from unloc_stream.progress import Progress
from unloc_stream.topics import key_to_topic
from unloc_stream.zenoh_wire import (
    SchemaInfo,
    WireTimes,
    declare_history_subscriber,
    fetch_schemas,
    is_schema_key,
)

SCHEMA_RETRY_S = 1.0
RECORD_ZSTD_LEVEL = 1
"""A recorder must keep up with the sensors: zstd level 1 compresses 2-3x as fast as level 3 (the
converter's) for files about 5 % larger (docs/live.md, ninth session)."""


def recorder_token_key(prefix: str, name: str) -> str:
    """The liveliness key a running recorder holds (the pipeline waits for it)."""
    return f"{prefix.rstrip('/')}/recorder/{name}"


@dataclass
class RecordStats:
    """What was written, per topic, and what could not be."""

    messages: int = 0
    nbytes: int = 0
    per_topic: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    bad_attachments: int = 0
    no_schema: int = 0
    rejected: int = 0
    writer: str = "normal priority"
    """Which thread wrote: at normal priority, at idle priority throughout, or idle until it fell behind."""
    latency_ms: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))
    max_waiting: int = 0
    """The most messages received and not yet written at once (the queue never drops; this is its peak)."""

    def as_dict(self) -> dict[str, Any]:
        """A JSON-friendly summary (latency: publish -> written, ms)."""
        lat = np.asarray(self.latency_ms, dtype=float)
        latency = {"p50": float(np.percentile(lat, 50)) if lat.size else None,
                   "p99": float(np.percentile(lat, 99)) if lat.size else None, "count": int(lat.size)}
        return {"latency_ms": latency, "messages": self.messages, "bytes": self.nbytes,
                "per_topic": dict(self.per_topic),
                "bad_attachments": self.bad_attachments, "no_schema": self.no_schema,
                "rejected": self.rejected, "writer": self.writer, "max_waiting": self.max_waiting}


WAITING_SHOWN = 20
"""Received messages not yet written from which the progress line says how many wait."""

WAITING_WARNED = 500
"""... and from which the recorder warns, once, that it falls behind (several seconds of six sensors)."""

TAKEOVER_BACKLOG = 150
"""Queued messages (about 2 s of six sensor streams) at which the writing leaves the idle-priority thread."""


class _IdleWriter:
    """Writes the recorder's queue from a thread at SCHED_IDLE, so that any woken thread of the live path
    (a receiver, the worker) takes the core at once. Such a thread may starve when the cores are busy; once
    the backlog passes TAKEOVER_BACKLOG the recorder's own thread (normal priority) takes over for good: an
    unprivileged thread cannot leave SCHED_IDLE again. One thread writes at a time, in order."""

    def __init__(self, recorder: Recorder, writer: Any, bar: Progress) -> None:
        self._recorder, self._writer, self._bar = recorder, writer, bar
        self._stop = threading.Event()
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="record:idle-writer", daemon=True)
        self._thread.start()

    @property
    def running(self) -> bool:
        """Whether the thread still writes (False once handed over, or after an error)."""
        return self._thread.is_alive() and not self._stop.is_set()

    def _run(self) -> None:
        import os

        with contextlib.suppress(AttributeError, OSError):  # not Linux: it writes at normal priority
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        rec = self._recorder
        try:
            while not self._stop.is_set():
                try:
                    item = rec._queue.get(timeout=0.1)
                except queue.Empty:
                    rec._retry_pending(self._writer, self._bar)
                    continue
                rec._handle(self._writer, self._bar, item)
        except BaseException as exc:  # a write failure: the recorder's thread raises it
            self.error = exc

    def hand_over(self) -> None:
        """Stop after the message in hand; the caller writes from here on. Raises the thread's error."""
        self._stop.set()
        self._thread.join()
        if self.error is not None:
            raise self.error


@dataclass(frozen=True)
class _Incoming:
    key: str
    data: bytes
    attachment: bytes | None
    sent_s: float | None = None


class Recorder:
    """Subscribe to `<prefix>/**` (or the chosen topics); write every sample with `McapWriter.write_raw`."""

    def __init__(self, session: Any, prefix: str, out: Path, topics: list[str] | None = None,
                 name: str = "recorder", flush_interval_s: float = 1.0, progress: bool = True,
                 compression: str = "zstd", zstd_level: int | None = None, yield_cpu: bool = False) -> None:
        self.session = session
        self.prefix = prefix.rstrip("/")
        self.out = Path(out)
        self.topics = {t if t.startswith("/") else "/" + t for t in topics} if topics else None
        self.name = name
        self.flush_interval_s = flush_interval_s
        self.compression = compression
        self.zstd_level = RECORD_ZSTD_LEVEL if zstd_level is None else zstd_level
        self.progress = progress
        self.yield_cpu = yield_cpu
        self.stats = RecordStats()
        self._queue: queue.Queue[_Incoming] = queue.Queue()
        self._schemas: dict[str, SchemaInfo] = {}
        self._pending: dict[str, list[tuple[WireTimes, bytes]]] = defaultdict(list)
        self._last_try: dict[str, float] = {}

    def _on_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        if is_schema_key(self.prefix, key):
            self._queue.put(_Incoming(key, sample.payload.to_bytes(), None))
            return
        att = sample.attachment
        data = sample.payload.to_bytes()
        ts = sample.timestamp
        sent = ts.get_time_as_ntp64().as_secs_f64() if ts is not None else None
        self._queue.put(_Incoming(key, data, att.to_bytes() if att is not None else None, sent))

    def run(self, stop: threading.Event, duration_s: float | None = None) -> RecordStats:
        """Record until `stop` is set (or `duration_s` passes), then drain and finish the file.

        On a failure (a full disk, say) the partial file stays, readable up to its last flush: a live
        drive cannot be recorded again. The error then says where it is."""
        from unloc_stream.mcap_writer import McapWriter

        deadline = None if duration_s is None else time.monotonic() + duration_s
        bar = Progress(f"record {self.out.name}", unit="msgs", enabled=self.progress)
        writer = McapWriter(self.out, flush_interval_s=self.flush_interval_s, compression=self.compression,
                            zstd_level=self.zstd_level, keep_partial=True)
        try:
            with writer:
                self._record(writer, stop, deadline, bar)
        except UnlocError as exc:
            if writer.partial.exists():
                raise UnlocError(f"{exc}; what was recorded up to its last flush is kept in "
                                 f"{writer.partial} (`unloc info` and `unloc replay` read it)") from None
            raise
        bar.close()
        return self.stats

    def _record(self, writer: Any, stop: threading.Event, deadline: float | None, bar: Progress) -> None:
        """Subscribe and write until stopped; then write what is left (not after a failure)."""
        # A history subscriber: a recorder started after the replay still gets /tf_static.
        sub = declare_history_subscriber(self.session, f"{self.prefix}/**", self._on_sample)
        token = self.session.liveliness().declare_token(recorder_token_key(self.prefix, self.name))
        idle = _IdleWriter(self, writer, bar) if self.yield_cpu else None
        if idle is not None:
            self.stats.writer = "idle priority"
        done = False
        try:
            while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
                if idle is not None:
                    if idle.running and self._queue.qsize() <= TAKEOVER_BACKLOG:
                        stop.wait(0.1)
                        continue
                    idle.hand_over()  # too far behind at idle priority (or failed): this thread writes
                    idle = None
                    self.stats.writer = (f"idle priority, then normal after {self.stats.messages} "
                                         f"messages (more than {TAKEOVER_BACKLOG} were waiting)")
                self._drain(writer, bar, block_s=0.1)
                self._retry_pending(writer, bar)
            done = True
        finally:
            token.undeclare()
            sub.undeclare()
            if idle is not None:
                if done:
                    idle.hand_over()
                else:  # the error in flight is the one to report, not the idle thread's echo of it
                    with contextlib.suppress(Exception):
                        idle.hand_over()
        self._drain(writer, bar, block_s=0.0)
        self._retry_pending(writer, bar, final=True)

    def _drain(self, writer: Any, bar: Progress, block_s: float) -> None:
        try:
            item = self._queue.get(timeout=block_s) if block_s > 0 else self._queue.get_nowait()
        except queue.Empty:
            return
        while True:
            self._handle(writer, bar, item)
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return

    def _handle(self, writer: Any, bar: Progress, item: _Incoming) -> None:
        if is_schema_key(self.prefix, item.key):
            try:
                info = SchemaInfo.unpack(item.data)
            except Exception:
                return
            self._schemas.setdefault(info.topic, info)
            return
        try:
            topic = key_to_topic(item.key, self.prefix)
            times = WireTimes.unpack(item.attachment)
        except ValueError as exc:
            self.stats.bad_attachments += 1
            if self.stats.bad_attachments <= 3:
                print(f"record: skipped a sample on {item.key}: {exc}", file=sys.stderr)
            return
        if self.topics is not None and topic not in self.topics:
            return
        if topic not in self._schemas and not self._lookup(topic):
            self._pending[topic].append((times, item.data))
            return
        self._write(writer, bar, topic, times, item.data)
        if item.sent_s is not None:
            self.stats.latency_ms.append(max(0.0, (time.time() - item.sent_s) * 1e3))

    def _lookup(self, topic: str, final: bool = False) -> bool:
        now = time.monotonic()
        if not final and now - self._last_try.get(topic, -1e9) < SCHEMA_RETRY_S:
            return False
        self._last_try[topic] = now
        found = fetch_schemas(self.session, self.prefix, topic, timeout_s=1.0)
        if topic in found:
            self._schemas[topic] = found[topic]
            return True
        return False

    def _retry_pending(self, writer: Any, bar: Progress, final: bool = False) -> None:
        for topic in list(self._pending):
            if topic in self._schemas or self._lookup(topic, final=final):
                for times, data in self._pending.pop(topic):
                    self._write(writer, bar, topic, times, data)
            elif final:
                lost = len(self._pending.pop(topic))
                self.stats.no_schema += lost
                print(f"record: {lost} message(s) on {topic} not written: no publisher answered "
                      f"for its schema", file=sys.stderr)

    def _write(self, writer: Any, bar: Progress, topic: str, times: WireTimes, data: bytes) -> None:
        info = self._schemas[topic]
        try:
            writer.write_raw(topic, info.schema_name, info.message_encoding, info.schema_encoding,
                             info.schema_data, data, times.log_time_ns, times.publish_time_ns, times.sequence)
        except UnlocError as exc:
            if "write failed" in str(exc) or "earlier write failed" in str(exc):
                raise
            self.stats.rejected += 1
            if self.stats.rejected <= 3:
                print(f"record: skipped a message on {topic}: {exc}", file=sys.stderr)
            return
        self.stats.messages += 1
        self.stats.nbytes += len(data)
        self.stats.per_topic[topic] += 1
        waiting = self._queue.qsize()
        if waiting >= WAITING_WARNED > self.stats.max_waiting:  # once, the first time it gets this far
            bar.print_above(f"record: {waiting} messages wait to be written: the host's CPU is short for "
                            f"this recorder (`--compression none` writes with the least); none is dropped, "
                            f"but they take memory until written")
        self.stats.max_waiting = max(self.stats.max_waiting, waiting)
        bar.update(1, len(data), extra=f"{waiting} waiting" if waiting >= WAITING_SHOWN else "")


