"""A replayed file's metadata and attachments (calibration, dataset facts) over Zenoh, so a recording of the
replay keeps them.

The replay answers queries on `<prefix>/_file/**`: one reply per record, `<prefix>/_file/metadata/<i>` or
`<prefix>/_file/attachment/<i>`, a msgpack map. The recorder asks when it starts and whenever a new
publisher session appears, and writes what it got (each distinct record once) when the recording ends.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

FILE_CHUNK = "_file"
MAX_RECORDS = 1024
"""Records one answer set may carry (metadata and attachments together); further ones are left out."""
MAX_ATTACHMENT_BYTES = 16 * 1024 * 1024
MAX_TOTAL_BYTES = 64 * 1024 * 1024
"""Bytes of attachments a recorder takes from the network in all."""
MAX_METADATA_BYTES = 1024 * 1024


@dataclass(frozen=True)
class FileRecord:
    """One metadata record (`data` a str -> str map) or attachment (`data` bytes, with its media type)."""

    kind: str  # "metadata" or "attachment"
    name: str
    data: Any
    media_type: str = ""
    log_time_ns: int = 0
    create_time_ns: int = 0

    def key(self) -> tuple[Any, ...]:
        """What makes two records the same record (a second replay of one file repeats them)."""
        body = tuple(sorted(self.data.items())) if self.kind == "metadata" else self.data
        return (self.kind, self.name, self.media_type, self.log_time_ns, self.create_time_ns, body)

    def pack(self) -> bytes:
        import msgpack

        obj: dict[str, Any] = {"name": self.name, "data": self.data}
        if self.kind == "attachment":
            obj.update(media_type=self.media_type, log_time=self.log_time_ns, create_time=self.create_time_ns)
        return msgpack.packb(obj, use_bin_type=True)

    @staticmethod
    def unpack(kind: str, payload: bytes) -> FileRecord:
        """Parse and check one reply; ValueError naming what is wrong."""
        import msgpack

        limit = MAX_ATTACHMENT_BYTES if kind == "attachment" else MAX_METADATA_BYTES
        if len(payload) > limit + 4096:
            raise ValueError(f"{len(payload)} bytes, over the limit of {limit}")
        try:
            obj = msgpack.unpackb(payload, raw=False, strict_map_key=True)
        except Exception as exc:
            raise ValueError(f"not msgpack ({type(exc).__name__})") from None
        if not isinstance(obj, dict) or not isinstance(obj.get("name"), str) or not obj["name"]:
            raise ValueError("not a map with a name")
        name, data = obj["name"][:256], obj.get("data")
        if kind == "metadata":
            if not isinstance(data, dict) or not all(isinstance(k, str) and isinstance(v, str)
                                                     for k, v in data.items()):
                raise ValueError(f"metadata {name!r}: data is not a string -> string map")
            return FileRecord("metadata", name, data)
        times = [obj.get("log_time"), obj.get("create_time")]
        if not isinstance(data, bytes) or not isinstance(obj.get("media_type"), str) or not all(
                isinstance(t, int) and 0 <= t < 2**63 for t in times):
            raise ValueError(f"attachment {name!r}: needs bytes data, a media type and two times")
        return FileRecord("attachment", name, data, obj["media_type"][:256], times[0], times[1])


def file_key(prefix: str, kind: str, index: int) -> str:
    return f"{prefix.rstrip('/')}/{FILE_CHUNK}/{kind}/{index}"


def read_file_records(reader: Any) -> list[FileRecord]:
    """The metadata and attachments of an open McapReader, in file order (attachments past the size
    limits are left out, with a line saying so)."""
    import sys

    out = [FileRecord("metadata", m.name, dict(m.data)) for m in reader.metadata()]
    total = 0
    for a in reader.attachments():
        if a.size > MAX_ATTACHMENT_BYTES or total + a.size > MAX_TOTAL_BYTES:
            print(f"replay: attachment {a.name!r} ({a.size} bytes) not offered to recorders: over "
                  f"{MAX_ATTACHMENT_BYTES >> 20} MiB each or {MAX_TOTAL_BYTES >> 20} MiB in all",
                  file=sys.stderr)
            continue
        total += a.size
        out.append(FileRecord("attachment", a.name, reader.attachment(a.name), a.media_type,
                              a.log_time_ns, a.create_time_ns))
    return out[:MAX_RECORDS]


class FileRecordServer:
    """Answers `<prefix>/_file/**` with the given records until closed."""

    def __init__(self, session: Any, prefix: str, records: list[FileRecord]) -> None:
        import zenoh

        self._prefix = prefix.rstrip("/")
        counts = {"metadata": 0, "attachment": 0}
        self._replies = []
        for r in records:
            self._replies.append((file_key(self._prefix, r.kind, counts[r.kind]), r.pack()))
            counts[r.kind] += 1
        self._queryable = session.declare_queryable(
            f"{self._prefix}/{FILE_CHUNK}/**", zenoh.handlers.Callback(self._on_query), complete=False)

    def _on_query(self, query: Any) -> None:
        import zenoh

        for key, payload in self._replies:
            if zenoh.KeyExpr(key).intersects(query.key_expr):
                query.reply(key, payload)

    def close(self) -> None:
        """Stop answering."""
        self._queryable.undeclare()

    def __enter__(self) -> FileRecordServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class FileRecordCollector:
    """Asks the network for file records (from a thread of its own, so the writer never waits) and keeps
    each distinct one once, within MAX_RECORDS and MAX_TOTAL_BYTES."""

    def __init__(self, session: Any, prefix: str, skip_names: frozenset[str] = frozenset()) -> None:
        self._session, self._prefix, self._skip = session, prefix.rstrip("/"), skip_names
        self._lock = threading.Lock()
        self._seen: set[tuple[Any, ...]] = set()
        self._records: list[FileRecord] = []
        self._bytes = 0
        self._threads: list[threading.Thread] = []
        self.refused: list[str] = []

    def ask(self, timeout_s: float = 2.0) -> None:
        """Query once in the background."""
        if self._session is None or len(self._threads) >= 64:
            return
        thread = threading.Thread(target=self._fetch, args=(timeout_s,), name="record:file-records",
                                  daemon=True)
        self._threads.append(thread)
        thread.start()

    def _fetch(self, timeout_s: float) -> None:
        try:
            replies = list(self._session.get(f"{self._prefix}/{FILE_CHUNK}/**", timeout=timeout_s))
        except Exception as exc:  # a closed session: nothing to add
            self.refused.append(f"file records not asked: {type(exc).__name__}")
            return
        for reply in replies:
            sample = reply.ok
            if sample is None:
                continue
            key = str(sample.key_expr)
            parts = key[len(self._prefix) + 1:].split("/") if key.startswith(self._prefix + "/") else []
            if len(parts) != 3 or parts[0] != FILE_CHUNK or parts[1] not in ("metadata", "attachment"):
                continue
            try:
                record = FileRecord.unpack(parts[1], sample.payload.to_bytes())
            except ValueError as exc:
                self.refused.append(f"{key[:120]}: {exc}")
                continue
            self._keep(record)

    def _keep(self, record: FileRecord) -> None:
        if record.name in self._skip:
            return
        size = len(record.data) if record.kind == "attachment" else 0
        with self._lock:
            key = record.key()
            if key in self._seen:
                return
            if len(self._records) >= MAX_RECORDS or self._bytes + size > MAX_TOTAL_BYTES:
                self.refused.append(f"{record.kind} {record.name!r}: over the limit of records or bytes")
                return
            self._seen.add(key)
            self._records.append(record)
            self._bytes += size

    def finish(self, timeout_s: float = 5.0) -> list[FileRecord]:
        """Wait (bounded) for the queries in flight; the records got, in arrival order."""
        for thread in self._threads:
            thread.join(timeout=timeout_s)
        with self._lock:
            return list(self._records)


def write_file_records(writer: Any, records: list[FileRecord]) -> None:
    """Add each record to an open McapWriter."""
    for r in records:
        if r.kind == "metadata":
            writer.add_metadata(r.name, r.data)
        else:
            writer.add_attachment(r.name, r.data, r.media_type, r.log_time_ns, r.create_time_ns)
