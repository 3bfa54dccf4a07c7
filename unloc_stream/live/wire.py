"""What goes on the wire: encodings, the msgpack attachment with the MCAP times, schema announcement.

A sample's payload is the MCAP message's bytes unchanged; its Zenoh encoding names the message encoding
and the schema (`application/protobuf;foxglove.PointCloud`); its attachment is a msgpack map
{log_time, publish_time, sequence, topic}. Each publishing process serves the schemas of its topics on
the queryable `<prefix>/_schema/**`, so a subscriber decodes or records without the source file.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

import msgpack

SCHEMA_CHUNK = "_schema"

# MCAP message encoding <-> Zenoh encoding (the MIME-like prefix; the schema name follows a ';').
_TO_ZENOH = {
    "protobuf": "application/protobuf",
    "json": "application/json",
    "cdr": "application/cdr",
    "cbor": "application/cbor",
    "msgpack": "application/msgpack",
    "ros1": "application/x-ros1",
    "flatbuffer": "application/x-flatbuffer",
}
_FROM_ZENOH = {v: k for k, v in _TO_ZENOH.items()}


def zenoh_encoding(message_encoding: str, schema_name: str) -> str:
    """The Zenoh encoding string of an MCAP channel, e.g. `application/protobuf;foxglove.PointCloud`."""
    base = _TO_ZENOH.get(message_encoding, f"application/x-{message_encoding}")
    return f"{base};{schema_name}" if schema_name else base


def parse_encoding(text: str) -> tuple[str, str]:
    """(message_encoding, schema_name) of a Zenoh encoding string; ValueError when it is not one of ours."""
    base, _, schema = str(text).partition(";")
    if base in _FROM_ZENOH:
        return _FROM_ZENOH[base], schema
    if base.startswith("application/x-"):
        return base[len("application/x-"):], schema
    raise ValueError(f"encoding {text!r} is not an MCAP message encoding")


def exception_text(exc: BaseException) -> str:
    """An exception's message, or its type where it has none (msgpack's FormatError says nothing)."""
    return str(exc) or type(exc).__name__


@dataclass(frozen=True)
class WireTimes:
    """The MCAP times and sequence that travel in a sample's attachment."""

    log_time_ns: int
    publish_time_ns: int
    sequence: int
    topic: str
    count: int | None = None

    def pack(self) -> bytes:
        """The msgpack attachment bytes (`count`, the publisher's own counter, shows receivers any gap)."""
        obj = {"log_time": self.log_time_ns, "publish_time": self.publish_time_ns, "sequence": self.sequence,
               "topic": self.topic}
        if self.count is not None:
            obj["count"] = self.count
        return msgpack.packb(obj)

    @staticmethod
    def unpack(data: bytes | None) -> WireTimes:
        """Parse an attachment from the network; ValueError naming the field that is missing, of the wrong
        type or out of range (times and `count` within 0..2^63-1, `count` >= 1, `sequence` a u32, `topic`
        an MCAP topic of at most MAX_TOPIC_CHARS). Nothing else escapes, whatever the bytes."""
        if not data:
            raise ValueError("sample has no attachment (log_time, publish_time, sequence, topic)")
        if len(data) > MAX_ATTACHMENT_BYTES:
            raise ValueError(f"attachment of {len(data)} bytes (at most {MAX_ATTACHMENT_BYTES})")
        try:
            obj = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True)
        except Exception as exc:
            raise ValueError(f"attachment is not msgpack: {exception_text(exc)}") from exc
        if not isinstance(obj, dict):
            raise ValueError("attachment is not a msgpack map")
        for name in ("log_time", "topic"):
            if name not in obj:
                raise ValueError(f"attachment field missing: {name!r}")
        log_time = _wire_int(obj, "log_time", 0, MAX_WIRE_INT)
        publish_time = _wire_int(obj, "publish_time", 0, MAX_WIRE_INT, default=log_time)
        sequence = _wire_int(obj, "sequence", 0, 2**32 - 1, default=0)
        count = _wire_int(obj, "count", 1, MAX_WIRE_INT, default=None)
        topic = obj["topic"]
        if not isinstance(topic, str):
            raise ValueError(f"attachment field 'topic' is a {type(topic).__name__}, not a string")
        if not topic.startswith("/") or len(topic) > MAX_TOPIC_CHARS or "\x00" in topic:
            raise ValueError(f"attachment field 'topic' {topic[:80]!r}: not an MCAP topic (starts with /, "
                             f"at most {MAX_TOPIC_CHARS} characters)")
        return WireTimes(log_time, publish_time, sequence, topic, count)


MAX_WIRE_INT = 2**63 - 1
"""Times and counters from the network must lie in 0..2^63-1 (int64 nanoseconds, msgpack's signed range)."""
MAX_ATTACHMENT_BYTES = 1024
"""An attachment is five small fields; anything larger is refused before it is parsed."""
MAX_TOPIC_CHARS = 512


def _wire_int(obj: dict[str, Any], name: str, low: int, high: int, default: Any = ...) -> Any:
    """obj[name] as an int within low..high (a bool, float or string is refused, not converted)."""
    if name not in obj:
        if default is ...:
            raise ValueError(f"attachment field missing: {name!r}")
        return default
    value = obj[name]
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"attachment field {name!r} is a {type(value).__name__} ({str(value)[:40]}), "
                         f"not an integer")
    if not low <= value <= high:
        raise ValueError(f"attachment field {name!r} = {value} is out of range ({low}..{high})")
    return value


@dataclass(frozen=True)
class SchemaInfo:
    """An MCAP channel's schema and encodings: enough to decode or to record a topic."""

    topic: str
    schema_name: str
    message_encoding: str
    schema_encoding: str
    schema_data: bytes

    def pack(self) -> bytes:
        """The msgpack reply of the schema queryable."""
        return msgpack.packb({"topic": self.topic, "schema_name": self.schema_name,
                              "message_encoding": self.message_encoding,
                              "schema_encoding": self.schema_encoding, "schema_data": self.schema_data},
                             use_bin_type=True)

    @staticmethod
    def unpack(data: bytes) -> SchemaInfo:
        """Parse a schema announcement from the network; ValueError when it is too large, not msgpack, or a
        field is missing or of the wrong type (nothing is converted: a number is no schema name)."""
        if len(data) > MAX_SCHEMA_BYTES:
            raise ValueError(f"schema announcement of {len(data)} bytes (at most {MAX_SCHEMA_BYTES})")
        try:
            obj = msgpack.unpackb(bytes(data), raw=False)
        except Exception as exc:
            raise ValueError(f"schema announcement is not msgpack: {exception_text(exc)}") from exc
        if not isinstance(obj, dict):
            raise ValueError("schema announcement is not a msgpack map")
        fields = []
        for name, kind in (("topic", str), ("schema_name", str), ("message_encoding", str),
                           ("schema_encoding", str), ("schema_data", bytes)):
            if name not in obj:
                raise ValueError(f"schema announcement lacks {name!r}")
            if not isinstance(obj[name], kind):
                raise ValueError(f"schema announcement field {name!r} is a {type(obj[name]).__name__}")
            fields.append(obj[name])
        info = SchemaInfo(*fields)
        if not info.topic.startswith("/") or len(info.topic) > MAX_TOPIC_CHARS:
            raise ValueError(f"schema announcement for {info.topic[:80]!r}: not an MCAP topic")
        longest = max(len(info.schema_name), len(info.message_encoding), len(info.schema_encoding))
        if longest > MAX_TOPIC_CHARS:
            raise ValueError(f"schema announcement for {info.topic}: a name of over {MAX_TOPIC_CHARS} "
                             f"characters")
        return info

    def matches(self, message_encoding: str, schema_name: str) -> bool:
        """Whether data sent with this message encoding and schema name (its Zenoh encoding) fits."""
        return self.message_encoding == message_encoding and self.schema_name == schema_name


MAX_SCHEMA_BYTES = 4 * 1024 * 1024
"""A schema announcement (a protobuf FileDescriptorSet, a JSON Schema) is kilobytes; larger is refused."""
MAX_SCHEMA_SOURCES = 16
"""Announcements kept per topic from distinct sessions, until the topic's first data picks one."""


def sample_source(sample: Any) -> str | None:
    """The Zenoh id of the session that stamped a sample (None when it carries no timestamp)."""
    ts = getattr(sample, "timestamp", None)
    if ts is None:
        return None
    try:
        return str(ts.get_id())
    except Exception:
        return None


class SchemaBook:
    """Which schema each topic is written or shown with: the one its own publisher announces.

    Announcements are offered with the session that sent them; the first data sample of a topic picks
    the announcement from its own session (its sample timestamp names it) whose schema name and message
    encoding are those of the data's Zenoh encoding, and from then on the topic keeps that schema. A
    peer announcing another schema for the topic, before or after, is refused (`refusals`): the first
    announcement no longer wins. Data without a timestamp takes any announcement that fits its
    encoding."""

    def __init__(self) -> None:
        self._offers: dict[str, dict[str | None, SchemaInfo]] = {}
        self.chosen: dict[str, SchemaInfo] = {}
        self._source: dict[str, str | None] = {}
        self.refusals: list[str] = []
        self._lock = threading.Lock()

    def offer(self, info: SchemaInfo, source: str | None) -> str | None:
        """Keep an announcement for its topic; the reason when it is refused (it differs from the schema
        the topic already has, or too many sessions announced this topic)."""
        with self._lock:
            chosen = self.chosen.get(info.topic)
            if chosen is not None:
                if chosen == info:
                    return None
                return self._refuse(info, source, f"the topic is already written as {chosen.schema_name} "
                                                  f"({chosen.message_encoding}) from its publisher")
            offers = self._offers.setdefault(info.topic, {})
            if source not in offers and len(offers) >= MAX_SCHEMA_SOURCES:
                return self._refuse(info, source, f"{MAX_SCHEMA_SOURCES} sessions announced this topic")
            offers[source] = info
            return None

    def choose(self, topic: str, message_encoding: str, schema_name: str, source: str | None
               ) -> SchemaInfo | None:
        """The topic's schema for data sent with this encoding from `source`: the one already chosen when
        it fits (None when it does not), else an announcement from the data's own session that fits."""
        with self._lock:
            chosen = self.chosen.get(topic)
            if chosen is not None:
                return chosen if chosen.matches(message_encoding, schema_name) else None
            offers = self._offers.get(topic, {})
            if source is not None:
                info = offers.get(source)
                candidates = [info] if info is not None else []
            else:
                candidates = list(offers.values())
            for info in candidates:
                if info.matches(message_encoding, schema_name):
                    self.chosen[topic] = info
                    self._source[topic] = source
                    self._offers.pop(topic, None)
                    for other_source, other in offers.items():
                        if other != info:
                            self._refuse(other, other_source, f"its publisher sends {schema_name} "
                                                              f"({message_encoding})")
                    return info
            for info in candidates:
                self._refuse(info, source, f"its data is sent as {schema_name} ({message_encoding})")
                offers.pop(source, None)
            return None

    def _refuse(self, info: SchemaInfo, source: str | None, why: str) -> str:
        text = (f"refused the schema {info.schema_name!r} ({info.message_encoding}) announced for "
                f"{info.topic}{f' by session {source}' if source else ''}: {why}")
        if len(self.refusals) < 1000:
            self.refusals.append(text)
        return text


def schema_key(prefix: str, topic: str) -> str:
    """The key of one topic's schema: `<prefix>/_schema/velodyne_left` for `/velodyne_left`."""
    return f"{prefix.rstrip('/')}/{SCHEMA_CHUNK}{topic}"


def is_schema_key(prefix: str, key: str) -> bool:
    """True for keys of the schema namespace (which the recorder does not record)."""
    return key.startswith(f"{prefix.rstrip('/')}/{SCHEMA_CHUNK}/")


class SchemaServer:
    """Serves (and puts) the schemas of this process's topics on `<prefix>/_schema/**` until closed."""

    def __init__(self, session: Any, prefix: str) -> None:
        import zenoh

        self._session = session
        self._block = zenoh.CongestionControl.BLOCK
        self._prefix = prefix.rstrip("/")
        self._infos: dict[str, SchemaInfo] = {}
        self._lock = threading.Lock()
        self._queryable = session.declare_queryable(
            f"{self._prefix}/{SCHEMA_CHUNK}/**", zenoh.handlers.Callback(self._on_query), complete=False)

    def add(self, info: SchemaInfo, announce: bool = True) -> None:
        """Serve one topic's schema and (by default) put it once for the subscribers already there."""
        with self._lock:
            self._infos[info.topic] = info
        if announce:
            self._session.put(schema_key(self._prefix, info.topic), info.pack(),
                              congestion_control=self._block, timestamp=self._session.new_timestamp())

    def announce_all(self) -> None:
        """Put every served schema again (after subscribers appeared), ahead of the data that needs it."""
        with self._lock:
            infos = list(self._infos.values())
        for info in infos:
            self._session.put(schema_key(self._prefix, info.topic), info.pack(),
                              congestion_control=self._block, timestamp=self._session.new_timestamp())

    def _on_query(self, query: Any) -> None:
        import zenoh

        with self._lock:
            infos = list(self._infos.values())
        for info in infos:
            key = schema_key(self._prefix, info.topic)
            if zenoh.KeyExpr(key).intersects(query.key_expr):
                query.reply(key, info.pack())

    def close(self) -> None:
        """Stop serving."""
        self._queryable.undeclare()

    def __enter__(self) -> SchemaServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def fetch_schemas(session: Any, prefix: str, topic: str | None = None, timeout_s: float = 2.0
                  ) -> dict[str, SchemaInfo]:
    """Ask the network for one topic's schema (all with topic=None): {topic: SchemaInfo} of the answers."""
    return {info.topic: info for _source, info in fetch_schema_offers(session, prefix, topic, timeout_s)}


def fetch_schema_offers(session: Any, prefix: str, topic: str | None = None, timeout_s: float = 2.0
                        ) -> list[tuple[str | None, SchemaInfo]]:
    """Ask the network for one topic's schema (all with topic=None): each answer with the Zenoh id of
    the session that gave it; answers that do not parse, or whose topic is not the key's, are left out."""
    key = schema_key(prefix, topic) if topic else f"{prefix.rstrip('/')}/{SCHEMA_CHUNK}/**"
    out: list[tuple[str | None, SchemaInfo]] = []
    for reply in session.get(key, timeout=timeout_s):
        sample = reply.ok
        if sample is None:
            continue
        try:
            info = SchemaInfo.unpack(sample.payload.to_bytes())
            if str(sample.key_expr) != schema_key(prefix, info.topic):
                continue
            replier = reply.replier_id
            source = str(replier.zid) if replier is not None else sample_source(sample)
        except Exception:
            continue
        if len(out) < 4 * MAX_SCHEMA_SOURCES:
            out.append((source, info))
    return out


class TopicPublisher:
    """One topic's publisher: BLOCK congestion control, a liveliness token, its schema announced.

    With `latched` > 0 it is a Zenoh advanced publisher that keeps its last `latched` messages, so a
    subscriber that joins later (see `declare_history_subscriber`) still gets one-off messages such
    as /tf_static.
    """

    def __init__(self, session: Any, prefix: str, info: SchemaInfo, schemas: SchemaServer,
                 express: bool = False, announce: bool = True, latched: int = 0) -> None:
        import zenoh

        from unloc_stream.topics import topic_to_key

        self.info = info
        self.key = topic_to_key(info.topic, prefix)
        self.encoding = zenoh_encoding(info.message_encoding, info.schema_name)
        self.latched = int(latched)
        schemas.add(info, announce=announce)
        options = {"encoding": zenoh.Encoding(self.encoding),
                   "congestion_control": zenoh.CongestionControl.BLOCK, "express": express}
        if self.latched > 0:
            import zenoh.ext

            self._publisher = zenoh.ext.declare_advanced_publisher(
                session, self.key, cache=zenoh.ext.CacheConfig(self.latched), publisher_detection=True,
                sample_miss_detection=zenoh.ext.MissDetectionConfig(), **options)
        else:
            self._publisher = session.declare_publisher(self.key, **options)
        self._token = session.liveliness().declare_token(self.key)
        self._session = session
        self._count = 0

    @property
    def matching(self) -> bool:
        """True when a subscriber matches this topic; always for a latched one (late ones catch up)."""
        return self.latched > 0 or bool(self._publisher.matching_status.matching)

    def put(self, data: bytes, log_time_ns: int, publish_time_ns: int | None = None,
            sequence: int | None = None) -> None:
        """Publish the message bytes with their times in the attachment."""
        self._count += 1
        times = WireTimes(int(log_time_ns), int(log_time_ns if publish_time_ns is None else publish_time_ns),
                          self._count if sequence is None else int(sequence), self.info.topic, self._count)
        # The publisher's clock on the sample lets receivers measure transport latency.
        self._publisher.put(data, attachment=times.pack(), timestamp=self._session.new_timestamp())

    def close(self) -> None:
        """Withdraw the token and the publisher."""
        self._token.undeclare()
        self._publisher.undeclare()


def declare_history_subscriber(session: Any, key: str, callback: Any) -> Any:
    """A subscriber on `key` that also fetches what latched publishers (`TopicPublisher(latched=N)`)
    hold, now and whenever one appears later; each message arrives once."""
    import zenoh
    import zenoh.ext

    return zenoh.ext.declare_advanced_subscriber(
        session, key, zenoh.handlers.Callback(callback),
        history=zenoh.ext.HistoryConfig(detect_late_publishers=True))


def local_schema(topic: str, schema_name: str) -> SchemaInfo:
    """The schema of a topic this project writes itself: Foxglove protobuf or one of schemas/*.json."""
    if schema_name.startswith("foxglove."):
        from unloc_stream.mcap import foxglove_msgs
        return SchemaInfo(topic, schema_name, foxglove_msgs.MESSAGE_ENCODING, foxglove_msgs.SCHEMA_ENCODING,
                          foxglove_msgs.schema_data(schema_name))
    from unloc_stream.mcap import schemas
    return SchemaInfo(topic, schema_name, schemas.MESSAGE_ENCODING, schemas.SCHEMA_ENCODING,
                      schemas.schema_bytes(schema_name))


def sample_age_ms(sample: Any, now_s: float | None = None) -> float | None:
    """Wall-clock milliseconds since the publisher stamped the sample (None when it carries no timestamp)."""
    import time

    ts = sample.timestamp
    if ts is None:
        return None
    sent = ts.get_time_as_ntp64().as_secs_f64()
    return max(0.0, ((time.time() if now_s is None else now_s) - sent) * 1e3)
