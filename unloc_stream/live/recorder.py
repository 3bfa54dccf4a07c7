"""Record Zenoh traffic under a prefix to MCAP: the payload bytes and the attachment's times unchanged.

Samples are queued by the Zenoh callback and written by the caller's thread, so the network thread never
waits on the disk. A topic's schema comes from the publisher's schema queryable the first time the topic
is seen; messages wait (in order) until it is known.
"""

from __future__ import annotations

import contextlib
import json
import queue
import sys
import threading
import time
from collections import defaultdict, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from unloc_stream.errors import NetworkError, UnlocError
from unloc_stream.live.file_records import FileRecordCollector, write_file_records
from unloc_stream.live.log_order import DEFAULT_HOLD_S, LogTimeOrder
from unloc_stream.live.wire import (
    SchemaBook,
    SchemaInfo,
    WireTimes,
    declare_history_subscriber,
    exception_text,
    fetch_schema_offers,
    is_schema_key,
    parse_encoding,
    sample_source,
)
from unloc_stream.progress import Progress
from unloc_stream.topics import key_to_topic

SCHEMA_RETRY_S = 1.0
MAX_TOPIC_KEY = 512
REPORTED_PER_KIND = 5
"""Faults of one kind (bad attachments, gaps, schemas refused, ...) said on stderr; the summary counts all."""
RECORD_ZSTD_LEVEL = 1
"""A recorder must keep up with the sensors: zstd level 1 compresses 2-3x as fast as level 3 (the
converter's) for files about 5 % larger (docs/live.md, ninth session)."""


MAX_GAP = 1_000_000
"""A publisher's count that jumps further than this (14 hours of a 20 Hz sensor) is taken as a counter
that started again (a new publisher, or a peer's garbage), not as that many lost messages."""
MAX_SOURCES = 4096
"""Publishers (topic and session) whose counts the recorder follows at once; the oldest is forgotten."""
MAX_TOPICS = 1000
"""Topics a recording takes (each is a channel of the file); samples of further topics are refused."""
MAX_PENDING_TOPICS = 64
"""Topics whose messages may wait for a schema at once (each is asked for once a second)."""
DEFAULT_MAX_QUEUE_MB = 1024
"""Received bytes waiting to be written (and for their schema) before new samples are dropped, counted
per topic: about 30 s of the six sensor streams, so a stall of seconds loses nothing."""
LOSS_METADATA = "unloc.record.loss"
"""The metadata record in which a recording says, per topic, what its publishers' counts show it lacks."""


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
    """The most messages received and not yet written at once (its peak)."""
    lost: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    """Per topic: messages its publishers sent that never arrived (gaps in their counts)."""
    gaps: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    before_first: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    """Per topic: messages a publisher had sent before this recorder heard it (its first count - 1)."""
    count_resets: int = 0
    dropped_full: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    """Per topic: samples dropped on arrival because the queue held its limit of bytes."""
    schema_mismatch: int = 0
    schemas_refused: list[str] = field(default_factory=list)
    too_many_topics: int = 0

    def as_dict(self) -> dict[str, Any]:
        """A JSON-friendly summary (latency: publish -> taken by the writer, before the log-time hold; ms)."""
        lat = np.asarray(self.latency_ms, dtype=float)
        latency = {"p50": float(np.percentile(lat, 50)) if lat.size else None,
                   "p99": float(np.percentile(lat, 99)) if lat.size else None, "count": int(lat.size)}
        return {"latency_ms": latency, "messages": self.messages, "bytes": self.nbytes,
                "per_topic": dict(self.per_topic),
                "bad_attachments": self.bad_attachments, "no_schema": self.no_schema,
                "rejected": self.rejected, "writer": self.writer, "max_waiting": self.max_waiting,
                "lost": {t: n for t, n in sorted(self.lost.items()) if n},
                "gaps": {t: n for t, n in sorted(self.gaps.items()) if n},
                "before_first": {t: n for t, n in sorted(self.before_first.items()) if n},
                "count_resets": self.count_resets,
                "dropped_queue_full": {t: n for t, n in sorted(self.dropped_full.items()) if n},
                "schema_mismatch": self.schema_mismatch, "schemas_refused": list(self.schemas_refused[:20]),
                "too_many_topics": self.too_many_topics}

    def loss_metadata(self) -> dict[str, str]:
        """The LOSS_METADATA record: what the publishers' counts show missing, per topic (JSON values)."""
        topics = sorted(set(self.per_topic) | {t for t, n in self.lost.items() if n}
                        | {t for t, n in self.dropped_full.items() if n})
        out = {"detected_by": "gaps in the count each publisher puts in every attachment",
               "lost_total": str(sum(self.lost.values()) + sum(self.dropped_full.values()))}
        for topic in topics:
            out[topic] = json.dumps({"written": self.per_topic.get(topic, 0), "lost": self.lost.get(topic, 0),
                                     "gaps": self.gaps.get(topic, 0),
                                     "dropped_queue_full": self.dropped_full.get(topic, 0),
                                     "before_first": self.before_first.get(topic, 0)}, sort_keys=True)
        return out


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
                    rec._write_due(self._writer, self._bar)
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
    encoding: str | None = None
    """The sample's Zenoh encoding (None: not checked, as for samples made in process)."""
    source: str | None = None
    """The Zenoh id of the session that stamped the sample (None: unknown)."""
    times: WireTimes | None = None
    """The attachment, parsed (and its count followed) on arrival; None: parse it when handled."""


class Recorder:
    """Subscribe to `<prefix>/**` (or the chosen topics); write every sample with `McapWriter.write_raw`."""

    def __init__(self, session: Any, prefix: str, out: Path, topics: list[str] | None = None,
                 name: str = "recorder", flush_interval_s: float = 1.0, progress: bool = True,
                 compression: str = "zstd", zstd_level: int | None = None, yield_cpu: bool = False,
                 max_queue_mb: float = DEFAULT_MAX_QUEUE_MB, order_hold_s: float = DEFAULT_HOLD_S) -> None:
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
        self.book = SchemaBook()
        self._schemas = self.book.chosen  # topic -> the schema it is written with
        self._pending: dict[str, list[tuple[WireTimes, bytes, tuple[str, str] | None, str | None]]] = (
            defaultdict(list))
        self._last_try: dict[str, float] = {}
        self.max_queue_bytes = int(max_queue_mb * 1e6)
        self._queued_bytes = 0
        self._bytes_lock = threading.Lock()
        self._counts: dict[tuple[str, str | None], int] = {}
        self._topics: set[str] = set()
        self._reported: dict[str, int] = defaultdict(int)
        self._order = LogTimeOrder(order_hold_s)
        self.file_records = FileRecordCollector(session, self.prefix, frozenset({LOSS_METADATA}))
        self._sources: set[str] = set()

    def _on_sample(self, sample: Any) -> None:
        """The Zenoh callback: follow the publisher's count and queue the sample (never blocks, never
        raises); past the byte limit the sample is dropped and counted for its topic."""
        try:
            key = str(sample.key_expr)
            data = sample.payload.to_bytes()
            source = sample_source(sample)
            if is_schema_key(self.prefix, key):
                if self._admit(key, data, None, source):
                    self._queue.put(_Incoming(key, data, None, source=source))
                return
            att = sample.attachment
            attachment = att.to_bytes() if att is not None else None
            try:
                times = WireTimes.unpack(attachment)
            except ValueError:
                times = None  # reported when handled, in order
            if not self._admit(key, data, times, source):
                return
            ts = sample.timestamp
            sent = ts.get_time_as_ntp64().as_secs_f64() if ts is not None else None
            self._queue.put(_Incoming(key, data, attachment, sent, str(sample.encoding), source, times))
        except Exception as exc:  # a callback that raises would only print Zenoh's traceback
            self._report(f"record: a sample could not be taken: {exception_text(exc)}", "callback")

    def _admit(self, key: str, data: bytes, times: WireTimes | None, source: str | None) -> bool:
        """Follow the count of a sample as it arrives and take its bytes into the queue's budget; False
        (counted for its topic) when the queue holds its limit already."""
        topic = key[len(self.prefix):]
        with self._bytes_lock:
            if times is not None and (self.topics is None or topic in self.topics):
                self._follow_count(topic, source, times)
            if self._queued_bytes + len(data) <= self.max_queue_bytes:
                self._queued_bytes += len(data)
                return True
            if topic not in self.stats.dropped_full and len(self.stats.dropped_full) >= MAX_TOPICS:
                topic = "(other topics)"
            self.stats.dropped_full[topic[:MAX_TOPIC_KEY]] += 1
            return False

    def _release(self, nbytes: int) -> None:
        with self._bytes_lock:
            self._queued_bytes = max(0, self._queued_bytes - nbytes)

    def _report(self, line: str, kind: str) -> None:
        """One line on stderr, for the first few faults of each kind only (the summary counts them all)."""
        self._reported[kind] += 1
        if self._reported[kind] <= REPORTED_PER_KIND:
            print(line, file=sys.stderr)

    def run(self, stop: threading.Event, duration_s: float | None = None) -> RecordStats:
        """Record until `stop` is set (or `duration_s` passes), then drain and finish the file.

        On a failure (a full disk, say) the partial file stays, readable up to its last flush: a live
        drive cannot be recorded again. The error then says where it is."""
        from unloc_stream.mcap.writer import McapWriter

        deadline = None if duration_s is None else time.monotonic() + duration_s
        bar = Progress(f"record {self.out.name}", unit="msgs", enabled=self.progress)
        writer = McapWriter(self.out, flush_interval_s=self.flush_interval_s, compression=self.compression,
                            zstd_level=self.zstd_level, keep_partial=True, ordered_chunks=True)
        try:
            with writer:
                self._record(writer, stop, deadline, bar)
        except UnlocError as exc:
            if writer.partial.exists():
                raise NetworkError(f"{exc}; what was recorded up to its last flush is kept in "
                                 f"{writer.partial} (`unloc info` and `unloc replay` read it)") from None
            raise
        bar.close()
        return self.stats

    def _record(self, writer: Any, stop: threading.Event, deadline: float | None, bar: Progress) -> None:
        """Subscribe and write until stopped; then write what is left (not after a failure)."""
        # A history subscriber: a recorder started after the replay still gets /tf_static.
        sub = declare_history_subscriber(self.session, f"{self.prefix}/**", self._on_sample)
        token = self.session.liveliness().declare_token(recorder_token_key(self.prefix, self.name))
        self.file_records.ask()  # a replay already running: its file's metadata and attachments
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
                self._write_due(writer, bar)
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
        for topic, times, data in self._order.drain():
            self._emit(writer, bar, topic, times, data)
        write_file_records(writer, self.file_records.finish())
        for line in self.file_records.refused[:REPORTED_PER_KIND]:
            print(f"record: {line}", file=sys.stderr)
        self.stats.schemas_refused = list(self.book.refusals)
        writer.add_metadata(LOSS_METADATA, self.stats.loss_metadata())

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
        self._release(len(item.data))
        if item.source is not None and item.source not in self._sources and len(self._sources) < MAX_SOURCES:
            self._sources.add(item.source)
            self.file_records.ask()  # a new publisher session may be a replay with a file's records
        if is_schema_key(self.prefix, item.key):
            try:
                info = SchemaInfo.unpack(item.data)
                if item.key != f"{self.prefix}/_schema{info.topic}":
                    raise ValueError(f"it announces {info.topic[:80]!r} on {item.key[:120]!r}")
            except ValueError as exc:
                self.stats.bad_attachments += 1
                self._report(f"record: skipped a schema announcement on {item.key[:120]}: {exc}", "schema")
                return
            refused = self.book.offer(info, item.source)
            if refused:
                self._report(f"record: {refused}", "refused")
            return
        try:
            topic = key_to_topic(item.key, self.prefix)
            times = item.times if item.times is not None else WireTimes.unpack(item.attachment)
            encoding = parse_encoding(item.encoding) if item.encoding is not None else None
        except ValueError as exc:
            self.stats.bad_attachments += 1
            self._report(f"record: skipped a sample on {item.key[:120]}: {exc}", "attachment")
            return
        if self.topics is not None and topic not in self.topics:
            return
        if item.times is None:  # made in process, not taken by _on_sample: its count is followed here
            with self._bytes_lock:
                self._follow_count(topic, item.source, times)
        if topic not in self._topics:
            if len(self._topics) >= MAX_TOPICS:
                self.stats.too_many_topics += 1
                self._report(f"record: skipped a sample on {topic[:120]}: the recording already has "
                             f"{MAX_TOPICS} topics", "topics")
                return
            self._topics.add(topic)
        if topic in self._pending:  # behind messages that wait for the schema: in order, after them
            self._pending[topic].append((times, item.data, encoding, item.source))
            self._hold(len(item.data))
            return
        info = self._schema_for(topic, encoding, item.source)
        if info is None:
            if topic in self._schemas:  # the topic has a schema and this sample does not fit it
                self._mismatch(topic, encoding, item.source)
                return
            if len(self._pending) >= MAX_PENDING_TOPICS:  # each is asked for once a second: a bound
                self.stats.no_schema += 1
                self._report(f"record: skipped a sample on {topic[:120]}: {MAX_PENDING_TOPICS} topics "
                             f"already wait for their schema", "topics")
                return
            self._pending[topic].append((times, item.data, encoding, item.source))
            self._hold(len(item.data))
            return
        self._write(writer, bar, topic, times, item.data)
        if item.sent_s is not None:
            self.stats.latency_ms.append(max(0.0, (time.time() - item.sent_s) * 1e3))

    def _hold(self, nbytes: int) -> None:
        """Messages waiting for their schema count against the queue's byte limit."""
        with self._bytes_lock:
            self._queued_bytes += nbytes

    def _mismatch(self, topic: str, encoding: tuple[str, str] | None, source: str | None) -> None:
        self.stats.schema_mismatch += 1
        info = self._schemas[topic]
        sent = f"{encoding[1]} ({encoding[0]})" if encoding else "?"
        self._report(f"record: skipped a sample on {topic}: it is sent as {sent}"
                     f"{f' by session {source}' if source else ''}, the topic is written as "
                     f"{info.schema_name} ({info.message_encoding})", "mismatch")

    def _follow_count(self, topic: str, source: str | None, times: WireTimes) -> None:
        """Account for the publisher's count: a gap is messages lost on the way (said once per gap)."""
        if times.count is None:
            return
        key = (topic, source)
        last = self._counts.pop(key, None)  # re-inserted last: the dict's order is the least recent first
        if last is None:
            if len(self._counts) >= MAX_SOURCES:
                self._counts.pop(next(iter(self._counts)))
            if times.count > 1:
                self.stats.before_first[topic] += min(times.count - 1, MAX_GAP)
        elif times.count <= last or times.count - last - 1 > MAX_GAP:
            self.stats.count_resets += 1
        elif times.count > last + 1:
            missing = times.count - last - 1
            if topic not in self.stats.lost and len(self.stats.lost) >= MAX_TOPICS:
                topic = "(other topics)"
            self.stats.lost[topic] += missing
            self.stats.gaps[topic] += 1
            self._report(f"record: {missing} message(s) on {topic} lost before they reached the recorder "
                         f"(the publisher's count went from {last} to {times.count})", "gap")
        self._counts[key] = times.count

    def _schema_for(self, topic: str, encoding: tuple[str, str] | None, source: str | None,
                    final: bool = False) -> SchemaInfo | None:
        """The schema the topic is written with, when this sample fits it; asks the network (at most once
        a second per topic) when the sample's own publisher has not announced it yet."""
        if encoding is None:  # a sample made in process: whatever the topic has
            info = self._schemas.get(topic)
            if info is None and self._lookup(topic, final):
                info = self._schemas.get(topic)
            return info
        info = self.book.choose(topic, encoding[0], encoding[1], source)
        if info is None and topic not in self._schemas and self._lookup(topic, final):
            info = self.book.choose(topic, encoding[0], encoding[1], source)
        self._note_refusals()
        return info

    def _note_refusals(self) -> None:
        while len(self.stats.schemas_refused) < len(self.book.refusals):
            line = self.book.refusals[len(self.stats.schemas_refused)]
            self.stats.schemas_refused.append(line)
            self._report(f"record: {line}", "refused")

    def _lookup(self, topic: str, final: bool = False) -> bool:
        """Ask the publishers for the topic's schema (rate-limited); True when some answer came."""
        now = time.monotonic()
        if not final and now - self._last_try.get(topic, -1e9) < SCHEMA_RETRY_S:
            return False
        self._last_try[topic] = now
        if self.session is None:
            return False
        offers = fetch_schema_offers(self.session, self.prefix, topic, timeout_s=1.0)
        for source, info in offers:
            if info.topic == topic:
                self.book.offer(info, source)
        return any(info.topic == topic for _source, info in offers)

    def _fits(self, topic: str, encoding: tuple[str, str] | None, source: str | None) -> SchemaInfo | None:
        """The topic's schema for this sample from what is known, without asking the network."""
        if encoding is None:
            return self._schemas.get(topic)
        info = self.book.choose(topic, encoding[0], encoding[1], source)
        self._note_refusals()
        return info

    def _retry_pending(self, writer: Any, bar: Progress, final: bool = False) -> None:
        """Write the messages that waited for their topic's schema, in order, once it is known; at the
        end (`final`) the rest are reported as not written."""
        for topic in list(self._pending):
            waiting = self._pending[topic]
            _times, _data, encoding0, source0 = waiting[0]
            if self._schema_for(topic, encoding0, source0, final=final) is None and not final:
                continue
            self._pending.pop(topic)
            lost = 0
            for times, data, encoding, source in waiting:
                self._release(len(data))
                if self._fits(topic, encoding, source) is not None:
                    self._write(writer, bar, topic, times, data)
                elif topic in self._schemas:
                    self._mismatch(topic, encoding, source)
                else:
                    lost += 1
            if lost:
                self.stats.no_schema += lost
                print(f"record: {lost} message(s) on {topic} not written: no publisher answered "
                      f"for its schema", file=sys.stderr)

    def _write(self, writer: Any, bar: Progress, topic: str, times: WireTimes, data: bytes) -> None:
        """Hold the message for log-time order (its bytes count against the queue's limit meanwhile)."""
        self._hold(len(data))
        self._order.push(times.log_time_ns, (topic, times, data))
        self._write_due(writer, bar)

    def _write_due(self, writer: Any, bar: Progress) -> None:
        for topic, times, data in self._order.due():
            self._release(len(data))
            self._emit(writer, bar, topic, times, data)

    def _emit(self, writer: Any, bar: Progress, topic: str, times: WireTimes, data: bytes) -> None:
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


