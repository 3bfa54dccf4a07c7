"""Replay an MCAP file over Zenoh: every chosen channel through its own publisher, at the recorded pace.

The payload is the message's bytes as read, the attachment carries its log/publish time and sequence,
each topic holds a liveliness token and its schema is served on `<prefix>/_schema/**`.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from unloc_stream.errors import ConfigError, FormatError, UnlocError
from unloc_stream.live.file_records import FileRecordServer, read_file_records
from unloc_stream.live.ros2_live import resolve_domain
from unloc_stream.live.wire import MAX_WIRE_INT, SchemaInfo, SchemaServer, TopicPublisher
from unloc_stream.progress import Progress
from unloc_stream.settings_file import JsonSettings
from unloc_stream.topics import TF_STATIC


def sensor_topics(path: Path) -> dict[str, str]:
    """Topic -> sensor of the file's rig (its unloc/convert.json; the default rig for a file without one,
    or one whose rig cannot be read: the replay goes on with what it can read)."""
    from unloc_stream.rig import default_rig, rig_of_file

    try:
        rig = rig_of_file(path)
    except UnlocError:
        rig = default_rig()
    return {topic: sensor for sensor, topic in rig.topics().items()}


@dataclass
class ReplayStats:
    """What a replay sent: messages and bytes per topic, passes over the file, how late it ran."""

    messages: int = 0
    nbytes: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    passes: int = 0
    max_late_ms: float = 0.0
    wall_s: float = 0.0
    preloaded_bytes: int | None = None

    def as_dict(self) -> dict[str, Any]:
        """A JSON-friendly summary (`preloaded_bytes`: what --preload held in memory, else None)."""
        return {"messages": self.messages, "bytes": self.nbytes, "per_topic": dict(self.per_topic),
                "passes": self.passes, "max_late_ms": round(self.max_late_ms, 3),
                "wall_s": round(self.wall_s, 3), "preloaded_bytes": self.preloaded_bytes}


def choose_topics(path: Path, available: list[str], topics: list[str] | None) -> list[str]:
    """The topics to replay (all by default); UnlocError for a missing one or for no sensor topic at all."""
    if not available:
        raise FormatError(f"{path}: no channel could be read (an empty or damaged file: `unloc info {path}` "
                         f"says which)")
    if topics:
        wanted = [t if t.startswith("/") else "/" + t for t in topics]
        missing = [t for t in wanted if t not in available]
        if missing:
            raise FormatError(f"{path}: no channel {missing[0]!r} (channels: {', '.join(sorted(available))})")
    else:
        wanted = list(available)
    known = sensor_topics(path)
    if not any(t in known for t in wanted):
        raise FormatError(f"{path}: no sensor topics among {', '.join(sorted(wanted)) or 'no channels'} "
                         f"(expected one of {', '.join(sorted(known))})")
    return wanted


def schema_infos(topics: dict[str, Any], chosen: list[str]) -> dict[str, SchemaInfo]:
    """The schema of each chosen topic, as the file stores it (reader.topics() entries)."""
    return {t: SchemaInfo(t, topics[t].schema_name, topics[t].message_encoding, topics[t].schema_encoding,
                          bytes(topics[t].schema_data)) for t in chosen}


def wait_for_subscribers(publishers: dict[str, TopicPublisher], timeout_s: float,
                         stop: threading.Event) -> list[str]:
    """Wait until every topic has a matching subscriber, the time is up or `stop` is set; the topics
    still unmatched."""
    deadline = time.monotonic() + max(0.0, timeout_s)
    while True:
        unmatched = [t for t, p in publishers.items() if not p.matching]
        if not unmatched or time.monotonic() >= deadline or stop.wait(0.01):
            return unmatched


def wait_for_tokens(session: Any, keys: list[str], timeout_s: float, stop: threading.Event) -> list[str]:
    """Wait until every liveliness key is visible to this session (so its peer is linked), the time is
    up or `stop` is set; those missing."""
    deadline = time.monotonic() + max(0.0, timeout_s)
    missing = list(keys)
    while missing:
        missing = [k for k in missing
                   if not any(r.ok is not None for r in session.liveliness().get(k, timeout=0.3))]
        if not missing or time.monotonic() >= deadline or stop.wait(0.05):
            break
    return missing


SHM_LINGER_S = 1.0
"""How long the replay keeps its session after the last message when Zenoh's shared memory carries it.

A large message travels as a reference into the sender's shared-memory pool, and a subscriber that
has not yet taken it when the sending session closes loses it: through a router, the last frame was
missed by some subscriber in 3 of 16 runs on a loaded machine, and in none of 16 with this wait
(0.25 s was not enough; docs/live.md)."""

LATCHED_TOPICS = frozenset({TF_STATIC})
"""One-off topics kept by their publisher for subscribers that join later (a recorder, the live view)."""
MAX_LATCHED = 1024


def latched_depth(topic: str, count: int | None) -> int:
    """How many messages of `topic` its publisher keeps for late subscribers: all of a latched topic."""
    if topic not in LATCHED_TOPICS:
        return 0
    return max(1, min(MAX_LATCHED, count or MAX_LATCHED))


def available_memory_bytes() -> int | None:
    """What the kernel says can still be allocated without swapping (MemAvailable); None where unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


PRELOAD_SHARE = 0.5
"""--preload may take at most this share of the available memory."""


def preload_messages(reader: Any, path: Path, chosen: list[str]) -> tuple[list[Any], int]:
    """Every message of the chosen topics and their bytes in all, read before publishing; UnlocError once
    they would need more than PRELOAD_SHARE of the available memory (nothing has been published then)."""
    available = available_memory_bytes()
    limit = None if available is None else int(available * PRELOAD_SHARE)
    held, total = [], 0
    for msg in reader.messages(topics=chosen):
        held.append(msg)
        total += len(msg.data)
        if limit is not None and total > limit:
            raise ConfigError(f"{path}: --preload: the chosen channels need more than {limit / 1e6:.0f} MB "
                             f"(half the available memory); choose fewer --topics or leave --preload out")
    return held, total


def open_replayable(path: Path) -> Any:
    """The McapReader a replay reads. A recorder's unfinished `OUT.mcap.partial` replays up to its damage;
    any other file must be finished: a truncated one is refused before anything is published."""
    from unloc_stream.mcap.reader import McapReader
    from unloc_stream.mcap.writer import PARTIAL_SUFFIX

    unfinished = path.name.endswith(PARTIAL_SUFFIX)
    reader = McapReader(path, tolerate_damage=unfinished)
    if not unfinished and not reader.finished:
        reader.close()
        raise FormatError(f"{path}: {reader.summary_note} (truncated at byte {reader.size}?); not replayed "
                         f"(`unloc info {path}` shows how far it reads)")
    return reader


@dataclass(frozen=True)
class ReplaySettings(JsonSettings):
    """What a replay publishes and at what pace: `unloc replay`'s options, which `unloc pipeline` passes
    to its replay process as they are (`to_json`, `from_json`). Checked here, once."""

    kind = "replay settings"

    file: Path
    topics: tuple[str, ...] | None = None
    """Topics to publish (None: every channel)."""
    rate: float = 1.0
    """Speed factor against the recorded pace."""
    fast: bool = False
    """Publish flat out, ignoring the recorded pace."""
    loop: bool = False
    preload: bool = False
    """Read the chosen channels into memory before publishing (no file reading beside the transport)."""
    wait_subscribers: float = 2.0
    """Seconds to wait for a subscriber on every topic before starting."""
    wait_for: tuple[str, ...] | None = None
    """Liveliness keys to see before starting."""
    ros2: bool = False
    """Also publish the frames, poses and transforms for ROS 2 nodes (rmw_zenoh's keys)."""
    domain: int | None = None
    """The ROS domain of `ros2` (None: $ROS_DOMAIN_ID, else 0), resolved when the settings are made."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "file", Path(self.file))
        for name in ("topics", "wait_for"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, tuple(str(t) for t in getattr(self, name)))
        if not self.fast and not (self.rate > 0 and math.isfinite(self.rate)):
            raise ConfigError(f"--rate {self.rate}: must be > 0 (or use --fast)")
        if not self.wait_subscribers >= 0:
            raise ConfigError(f"--wait-subscribers {self.wait_subscribers}: must be >= 0 seconds")
        object.__setattr__(self, "domain", resolve_domain(self.ros2, self.domain))

    @property
    def ros2_domain(self) -> int | None:
        """The ROS domain the replay also publishes in; None: no ROS 2 topics."""
        return self.domain if self.ros2 else None


def replay(session: Any, settings: ReplaySettings, prefix: str, stop: threading.Event | None = None,
           progress: bool = True, linger_s: float = 0.0) -> ReplayStats:
    """Publish the file's chosen channels; returns when the file (or the stop event) ends it.

    With `preload` the messages are read into memory first, so no file reading runs beside the
    transport while publishing (as with live sensors); every pass of `loop` reuses them. After the
    last message the session stays open `linger_s` (see SHM_LINGER_S). With `settings.ros2` the messages
    are also published for ROS 2 nodes (ros2_live.Ros2TopicBridge)."""
    path, rate, fast, loop = settings.file, settings.rate, settings.fast, settings.loop
    topics = list(settings.topics) if settings.topics else None
    wait_subscribers_s, wait_tokens = settings.wait_subscribers, settings.wait_for
    ros2_domain = settings.ros2_domain
    stop = stop or threading.Event()
    stats = ReplayStats()
    started = time.monotonic()
    with open_replayable(path) as reader:
        table = reader.topics()
        chosen = choose_topics(path, list(table), topics)
        counts = [table[t].count for t in chosen]
        total = None if any(c is None for c in counts) else sum(counts)
        infos = schema_infos(table, chosen)
        held = None
        if settings.preload:
            held, stats.preloaded_bytes = preload_messages(reader, path, chosen)
        with SchemaServer(session, prefix) as schemas, \
                FileRecordServer(session, prefix, read_file_records(reader)):
            publishers = {t: TopicPublisher(session, prefix, infos[t], schemas, announce=False,
                                            latched=latched_depth(t, table[t].count))
                          for t in chosen}
            bridge = None
            if ros2_domain is not None:
                from unloc_stream.live.ros2_live import Ros2TopicBridge
                from unloc_stream.mcap.ros2_types import base_frame_of

                bridge = Ros2TopicBridge(session, ros2_domain, table, chosen,
                                         base_frame=base_frame_of(reader))
            try:
                missing = wait_for_tokens(session, list(wait_tokens or []), wait_subscribers_s, stop)
                if missing and not stop.is_set():
                    print(f"replay: starting without {', '.join(missing)} (not seen within "
                          f"{wait_subscribers_s:g} s)", file=sys.stderr)
                unmatched = wait_for_subscribers(publishers, wait_subscribers_s, stop)
                if unmatched and wait_subscribers_s > 0 and not stop.is_set():
                    print(f"replay: no subscriber for {', '.join(unmatched)} within "
                          f"{wait_subscribers_s:g} s; publishing anyway", file=sys.stderr)
                schemas.announce_all()
                bar = Progress(f"replay {path.name}", total=None if loop else total, enabled=progress)
                while not stop.is_set():
                    source = held if held is not None else reader.messages(topics=chosen)
                    _one_pass(source, publishers, rate, fast, stop, stats, bar, path, bridge)
                    stats.passes += 1
                    if not loop:
                        break
                bar.close()
                if reader.damage:
                    print(f"replay: {reader.damage} (a file its writer did not finish: replayed up to there)",
                          file=sys.stderr)
            finally:
                if stats.messages and linger_s > 0:
                    time.sleep(linger_s)
                for pub in publishers.values():
                    pub.close()
                if bridge is not None:
                    bridge.close()
    stats.wall_s = time.monotonic() - started
    return stats


def _one_pass(messages: Iterable[Any], publishers: dict[str, TopicPublisher], rate: float,
              fast: bool, stop: threading.Event, stats: ReplayStats, bar: Progress, path: Path | None = None,
              bridge: Any = None) -> None:
    wall0: float | None = None
    log0 = 0
    for msg in messages:
        if stop.is_set():
            return
        if wall0 is None:
            wall0, log0 = time.monotonic(), msg.log_time_ns
        if not fast:
            target = wall0 + (msg.log_time_ns - log0) / 1e9 / rate
            delay = target - time.monotonic()
            if delay > 0:
                if stop.wait(delay):
                    return
            else:
                stats.max_late_ms = max(stats.max_late_ms, -delay * 1e3)
        if max(msg.log_time_ns, msg.publish_time_ns) > MAX_WIRE_INT:
            raise FormatError(f"{path}: {msg.topic}: message at log time {msg.log_time_ns} (publish time "
                             f"{msg.publish_time_ns}): beyond 2^63-1 ns, which no receiver takes; not sent")
        publishers[msg.topic].put(msg.data, msg.log_time_ns, msg.publish_time_ns, msg.sequence)
        if bridge is not None:
            bridge.put(msg.topic, msg.data, msg.log_time_ns)
        stats.messages += 1
        stats.nbytes += len(msg.data)
        stats.per_topic[msg.topic] = stats.per_topic.get(msg.topic, 0) + 1
        bar.update(1, len(msg.data))
