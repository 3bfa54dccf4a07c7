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
        """Parse an attachment; ValueError naming what is missing or malformed."""
        if not data:
            raise ValueError("sample has no attachment (log_time, publish_time, sequence, topic)")
        try:
            obj = msgpack.unpackb(bytes(data), raw=False)
        except Exception as exc:
            raise ValueError(f"attachment is not msgpack: {exception_text(exc)}") from exc
        if not isinstance(obj, dict):
            raise ValueError("attachment is not a msgpack map")
        try:
            log_time = int(obj["log_time"])
            publish_time = int(obj.get("publish_time", log_time))
            sequence = int(obj.get("sequence", 0))
            topic = str(obj["topic"])
            count = int(obj["count"]) if "count" in obj else None
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"attachment field missing or wrong type: {exc}") from exc
        if log_time < 0 or publish_time < 0 or not 0 <= sequence < 2**32 or not topic.startswith("/"):
            raise ValueError(f"attachment values out of range: {obj!r}")
        return WireTimes(log_time, publish_time, sequence, topic, count)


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
        """Parse a schema reply; ValueError when fields are missing."""
        obj = msgpack.unpackb(bytes(data), raw=False)
        try:
            return SchemaInfo(str(obj["topic"]), str(obj["schema_name"]), str(obj["message_encoding"]),
                              str(obj["schema_encoding"]), bytes(obj["schema_data"]))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"schema announcement lacks {exc}") from exc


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
                              congestion_control=self._block)

    def announce_all(self) -> None:
        """Put every served schema again (after subscribers appeared), ahead of the data that needs it."""
        with self._lock:
            infos = list(self._infos.values())
        for info in infos:
            self._session.put(schema_key(self._prefix, info.topic), info.pack(),
                              congestion_control=self._block)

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
    key = schema_key(prefix, topic) if topic else f"{prefix.rstrip('/')}/{SCHEMA_CHUNK}/**"
    out: dict[str, SchemaInfo] = {}
    for reply in session.get(key, timeout=timeout_s):
        sample = reply.ok
        if sample is None:
            continue
        try:
            info = SchemaInfo.unpack(sample.payload.to_bytes())
        except Exception:
            continue
        out[info.topic] = info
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
        from unloc_stream import foxglove_msgs

        return SchemaInfo(topic, schema_name, foxglove_msgs.MESSAGE_ENCODING, foxglove_msgs.SCHEMA_ENCODING,
                          foxglove_msgs.schema_data(schema_name))
    from unloc_stream import schemas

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
