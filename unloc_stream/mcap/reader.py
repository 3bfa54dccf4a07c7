"""McapReader: messages of chosen topics in log-time order over the index, or streamed from a damaged file.

A file with a valid summary is read through its chunk index: only the chunks that hold the wanted
topics and times are decompressed, and chunks are merged lazily so memory stays at the chunks that
overlap the current time. A file without a usable summary (a killed recording, a truncated copy) is
streamed record by record in file order, each chunk's messages sorted by log time, and the first
damage met (truncation, CRC mismatch, malformed record) ends the stream with a message naming the
file and the byte offset. `decode()` turns a message into numpy-friendly values.
"""

from __future__ import annotations

import heapq
import os
import stat
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

from deflate import crc32

from unloc_stream.errors import FormatError, InputError
from unloc_stream.limits import record_limit_text
from unloc_stream.mcap import records as rec
from unloc_stream.mcap.decode import (
    CompressedImageMsg,
    FrameTransformMsg,
    LocationFixMsg,
    PointCloudMsg,
    PoseMsg,
    RawImageMsg,
    decode,
)
from unloc_stream.progress import Progress

__all__ = [
    "AttachmentInfo",
    "ChannelInfo",
    "CompressedImageMsg",
    "FrameTransformMsg",
    "LocationFixMsg",
    "McapReader",
    "MetadataInfo",
    "PointCloudMsg",
    "PoseMsg",
    "RawImageMsg",
    "RawMessage",
    "ScanReport",
    "TopicInfo",
    "decode",
]

_FAR_FUTURE = (1 << 64) - 1


@dataclass(frozen=True, slots=True)
class RawMessage:
    """One message as stored: its channel's topic and schema, its times, and its bytes unchanged."""

    topic: str
    schema_name: str
    schema_encoding: str
    message_encoding: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes
    channel_id: int = 0
    schema_data: bytes = b""


@dataclass(frozen=True, slots=True)
class TopicInfo:
    """What a topic carries (the replayer announces it): schema name, encodings, schema bytes, count."""

    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str
    metadata: dict[str, str]
    count: int | None


@dataclass(slots=True)
class ChannelInfo:
    """Per-channel statistics of a file: count, first and last log time (ns), bytes of message data.

    `bytes` is None when the figures came from the index alone (see McapReader.channels).
    """

    topic: str
    schema_name: str
    message_encoding: str
    count: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    bytes: int | None = 0
    schema_encoding: str = ""
    channel_id: int = 0

    @property
    def rate_hz(self) -> float | None:
        """Mean message rate over the channel's span; None with fewer than two messages or no span."""
        if self.count < 2 or self.first_ns is None or self.last_ns is None or self.last_ns <= self.first_ns:
            return None
        return (self.count - 1) * 1e9 / (self.last_ns - self.first_ns)


@dataclass(frozen=True, slots=True)
class MetadataInfo:
    """A Metadata record: name, string map, and its byte offset."""

    name: str
    data: dict[str, str]
    offset: int


@dataclass(frozen=True, slots=True)
class AttachmentInfo:
    """An Attachment record without its data: name, media type, times, size and byte offset."""

    name: str
    media_type: str
    log_time_ns: int
    create_time_ns: int
    size: int
    offset: int


@dataclass(slots=True)
class ScanReport:
    """Everything one pass over a file found, and the first damage that stopped it (None: no damage)."""

    path: Path
    size: int
    profile: str = ""
    library: str = ""
    channels: list[ChannelInfo] = field(default_factory=list)
    metadata: list[MetadataInfo] = field(default_factory=list)
    attachments: list[AttachmentInfo] = field(default_factory=list)
    chunks: int = 0
    compression: dict[str, int] = field(default_factory=dict)
    message_count: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    has_footer: bool = False
    has_summary: bool = False
    read_up_to: int = 0
    damage: str | None = None


class _Damage(Exception):
    """Internal: the walk hit damage; the text names the byte offset (the caller adds the file)."""


class _Pass:
    """State of one pass over the records in file order."""

    def __init__(self, verify: bool) -> None:
        self.verify = verify
        self.crc = crc32(rec.MAGIC) if verify else 0
        self.metadata: list[MetadataInfo] = []
        self.attachments: list[AttachmentInfo] = []
        self.profile = ""
        self.library = ""
        self.chunks = 0
        self.compression: dict[str, int] = {}
        self.footer_at: int | None = None
        self.statistics: rec.StatisticsRecord | None = None
        self.statistics_at = 0
        self.summary_start: int | None = None
        self.good_end = len(rec.MAGIC)
        self.damage: str | None = None


class McapReader:
    """Read an MCAP file: channels(), topics(), messages(topics, start_ns, end_ns), metadata, attachments.

    `tolerate_damage=False` raises UnlocError (file and byte offset) after the last readable message of
    a damaged file; `True` stops quietly and leaves the statement in `self.damage`.
    """

    def __init__(self, path: str | os.PathLike[str], tolerate_damage: bool = False) -> None:
        self.path = Path(path)
        self.tolerate_damage = tolerate_damage
        self.damage: str | None = None
        try:
            mode = os.stat(self.path).st_mode
        except OSError:
            mode = None  # open() below says why
        if mode is not None and not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
            # Opening a FIFO would wait for a writer; /dev/zero would read as an endless file.
            raise InputError(f"{self.path}: not a regular file (a pipe, device or socket is no MCAP file)")
        try:
            self._file = open(self.path, "rb")  # noqa: SIM115 - closed by close()
        except OSError as exc:
            raise InputError(f"{self.path}: cannot open: {exc.strerror}") from None
        try:
            self.size = os.fstat(self._file.fileno()).st_size
            self._check_magic()
        except BaseException:
            self._file.close()
            raise
        self._schemas: dict[int, rec.SchemaRecord] = {}
        self._channels: dict[int, rec.ChannelRecord] = {}
        self._chunk_indexes: list[rec.ChunkIndexRecord] = []
        self._attachment_indexes: list[rec.AttachmentIndexRecord] = []
        self._metadata_indexes: list[tuple[int, int, str]] = []
        self._statistics: rec.StatisticsRecord | None = None
        self._scan: ScanReport | None = None
        self.finished = False  # the file ends in a Footer record and the closing magic
        self.summary_note = self._read_summary()
        self.indexed = self.summary_note is None and bool(self._chunk_indexes)

    # -- opening ---------------------------------------------------------------------------------

    def _check_magic(self) -> None:
        if self.size == 0:
            raise FormatError(f"{self.path}: empty file (0 bytes), not an MCAP file")
        head = self._pread(0, len(rec.MAGIC))
        if head != rec.MAGIC:
            if len(head) < len(rec.MAGIC) and rec.MAGIC.startswith(head):
                raise FormatError(f"{self.path}: truncated at byte {self.size}, inside the MCAP magic")
            raise FormatError(f"{self.path}: not an MCAP file: bad magic at byte 0 ({head[:8]!r})")

    def _pread(self, offset: int, length: int) -> bytes:
        """Up to `length` bytes at `offset`, without touching a file position (iterations may interleave)."""
        fd = self._file.fileno()
        parts = []
        while length > 0:
            part = os.pread(fd, min(length, 1 << 30), offset)
            if not part:
                break
            parts.append(part)
            offset += len(part)
            length -= len(part)
        return parts[0] if len(parts) == 1 else b"".join(parts)

    def _read_at(self, offset: int, length: int) -> bytes:
        data = self._pread(offset, length)
        if len(data) != length:
            raise _Damage(f"truncated: {length} bytes wanted at byte {offset}, file ends at byte {self.size}")
        return data

    def _read_summary(self) -> str | None:
        """Load the summary section; a note why it cannot be used (None: usable, indexed reading)."""
        tail = len(rec.MAGIC) + rec.FOOTER_SIZE
        if self.size < 2 * len(rec.MAGIC) + rec.FOOTER_SIZE:
            return "file too short to hold a footer"
        try:
            footer_at = self.size - tail
            raw = self._read_at(footer_at, tail)
            if raw[-8:] != rec.MAGIC:
                return "no closing magic: the file was not finished"
            opcode, length = rec.RECORD_HEAD.unpack_from(raw)
            if opcode != rec.FOOTER or length != rec.FOOTER_SIZE - 9:
                return f"no Footer record at byte {footer_at}"
            self.finished = True
            footer = rec.parse_footer(raw[9 : rec.FOOTER_SIZE])
            if footer.summary_start == 0:
                return "no summary section"
            if not 8 <= footer.summary_start <= footer_at:
                return (
                    f"Footer at byte {footer_at} points outside the file (summary at {footer.summary_start})"
                )
            too_big = record_limit_text(footer_at - footer.summary_start)
            if too_big:
                return f"summary section at byte {footer.summary_start} of {too_big}"
            summary = self._read_at(footer.summary_start, footer_at - footer.summary_start)
            if footer.summary_crc:
                crc = crc32(raw[: rec.FOOTER_SIZE - 4], crc32(summary))
                if crc != footer.summary_crc:
                    return (
                        f"summary CRC mismatch (Footer at byte {footer_at} stores "
                        f"0x{footer.summary_crc:08x}, computed 0x{crc:08x})"
                    )
            self._parse_summary(summary, footer.summary_start)
        except (_Damage, rec.RecordError) as exc:
            return f"unreadable summary: {exc}"
        return None

    def _parse_summary(self, summary: bytes, base: int) -> None:
        pos = 0
        view = memoryview(summary)
        while pos < len(summary):
            if len(summary) - pos < 9:
                raise rec.RecordError(f"record header cut off at byte {base + pos}")
            opcode, length = rec.RECORD_HEAD.unpack_from(summary, pos)
            body = view[pos + 9 : pos + 9 + length]
            if len(body) != length:
                raise rec.RecordError(
                    f"{rec.record_name(opcode)} record at byte {base + pos} runs past the summary"
                )
            if opcode == rec.SCHEMA:
                s = rec.parse_schema(body)
                self._schemas[s.id] = s
            elif opcode == rec.CHANNEL:
                c = rec.parse_channel(body)
                self._channels[c.id] = c
            elif opcode == rec.CHUNK_INDEX:
                self._chunk_indexes.append(rec.parse_chunk_index(body))
            elif opcode == rec.STATISTICS:
                self._statistics = rec.parse_statistics(body)
            elif opcode == rec.ATTACHMENT_INDEX:
                self._attachment_indexes.append(rec.parse_attachment_index(body))
            elif opcode == rec.METADATA_INDEX:
                self._metadata_indexes.append(rec.parse_metadata_index(body))
            pos += 9 + length

    # -- what the file holds ---------------------------------------------------------------------

    def topics(self) -> dict[str, TopicInfo]:
        """Topic -> schema name, encodings, schema bytes and count (from the summary, else from a scan)."""
        if not self.indexed:
            self.scan()
        counts = self._statistics.channel_message_counts if self.indexed and self._statistics else {}
        scanned = {c.channel_id: c.count for c in self._scan.channels} if self._scan else {}
        out: dict[str, TopicInfo] = {}
        for ch in self._channels.values():
            schema = self._schemas.get(ch.schema_id)
            count = counts.get(ch.id, scanned.get(ch.id))
            out[ch.topic] = TopicInfo(
                ch.topic,
                schema.name if schema else "",
                schema.encoding if schema else "",
                schema.data if schema else b"",
                ch.message_encoding,
                dict(ch.metadata),
                count,
            )
        return out

    def channels(self) -> list[ChannelInfo]:
        """Per-channel count, first and last log time (and bytes once the file was scanned).

        An indexed file answers from its message indexes without decompressing any chunk (`bytes` is
        then None); otherwise, or after `scan()`, the figures come from the full pass.
        """
        if self._scan is None and self.indexed:
            stats = self._index_channel_stats()
            if stats is not None:
                return stats
        return self.scan().channels

    def _index_channel_stats(self) -> list[ChannelInfo] | None:
        """Channel statistics from the MessageIndex records after each chunk; None when some are missing."""
        infos: dict[int, ChannelInfo] = {}
        for cid, ch in sorted(self._channels.items()):
            schema = self._schemas.get(ch.schema_id)
            infos[cid] = ChannelInfo(
                ch.topic,
                schema.name if schema else "",
                ch.message_encoding,
                bytes=None,
                schema_encoding=schema.encoding if schema else "",
                channel_id=cid,
            )
        for index in self._chunk_indexes:
            if not index.message_index_offsets:
                return None
            start = min(index.message_index_offsets.values())
            too_big = record_limit_text(index.message_index_length)
            if too_big:
                raise FormatError(f"{self.path}: MessageIndex records at byte {start}: {too_big}")
            try:
                block = self._read_at(start, index.message_index_length)
            except _Damage as exc:
                raise FormatError(f"{self.path}: {exc}") from None
            for cid, offset in index.message_index_offsets.items():
                at = offset - start
                try:
                    opcode, _ = rec.RECORD_HEAD.unpack_from(block, at)
                    records = rec.parse_message_index(memoryview(block)[at + 9 :])
                except (struct.error, rec.RecordError) as exc:
                    raise FormatError(
                        f"{self.path}: malformed MessageIndex record at byte {offset}: {exc}"
                    ) from None
                info = infos.get(cid)
                if opcode != rec.MESSAGE_INDEX or info is None:
                    raise FormatError(
                        f"{self.path}: ChunkIndex points to byte {offset}, not a MessageIndex record "
                        f"of a known channel"
                    )
                if records.size == 0:
                    continue
                times = records[:, 0]
                lo, hi = int(times.min()), int(times.max())
                info.count += int(records.shape[0])
                info.first_ns = lo if info.first_ns is None else min(info.first_ns, lo)
                info.last_ns = hi if info.last_ns is None else max(info.last_ns, hi)
        return list(infos.values())

    def metadata(self) -> list[MetadataInfo]:
        """The Metadata records, in file order."""
        if self.indexed:
            out = []
            for offset, length, _name in self._metadata_indexes:
                body = self._record_body(offset, length, rec.METADATA)
                name, data = rec.parse_metadata(body)
                out.append(MetadataInfo(name, data, offset))
            return out
        return self.scan().metadata

    def attachments(self) -> list[AttachmentInfo]:
        """The Attachment records (without data), in file order."""
        if self.indexed:
            return [
                AttachmentInfo(a.name, a.media_type, a.log_time, a.create_time, a.data_size, a.offset)
                for a in self._attachment_indexes
            ]
        return self.scan().attachments

    def attachment(self, name: str) -> bytes:
        """The data of the first attachment called `name`; UnlocError when there is none."""
        for info in self.attachments():
            if info.name == name:
                _, length = rec.RECORD_HEAD.unpack(self._pread(info.offset, 9))
                too_big = record_limit_text(length)
                if too_big:
                    raise FormatError(f"{self.path}: Attachment record at byte {info.offset}: {too_big}")
                body = self._pread(info.offset + 9, length)
                try:
                    a = rec.parse_attachment(body)
                except rec.RecordError as exc:
                    raise FormatError(
                        f"{self.path}: malformed Attachment record at byte {info.offset}: {exc}"
                    ) from None
                if a.crc and a.crc != a.computed_crc:
                    raise FormatError(f"{self.path}: CRC mismatch in Attachment record at byte {info.offset}")
                return body[a.data_at : a.data_at + a.data_size]
        raise FormatError(f"{self.path}: no attachment named {name!r}")

    def _record_body(self, offset: int, length: int, opcode: int) -> bytes:
        too_big = record_limit_text(length)
        if too_big:
            raise FormatError(f"{self.path}: {rec.record_name(opcode)} record at byte {offset}: {too_big}")
        try:
            raw = self._read_at(offset, length)
        except _Damage as exc:
            raise FormatError(f"{self.path}: {exc}") from None
        op, size = rec.RECORD_HEAD.unpack_from(raw)
        if op != opcode:
            raise FormatError(
                f"{self.path}: expected a {rec.record_name(opcode)} record at byte {offset}, "
                f"found {rec.record_name(op)}"
            )
        return raw[9 : 9 + size]

    # -- messages --------------------------------------------------------------------------------

    def messages(
        self, topics: Iterable[str] | None = None, start_ns: int | None = None, end_ns: int | None = None
    ) -> Iterator[RawMessage]:
        """Messages of `topics` (None: all) with start_ns <= log_time < end_ns, in log-time order.

        A file without a usable summary is streamed in file order (each chunk sorted by log time).
        """
        wanted = None if topics is None else set(topics)
        start = 0 if start_ns is None else int(start_ns)
        end = _FAR_FUTURE if end_ns is None else int(end_ns)
        if self.indexed:
            yield from self._indexed_messages(wanted, start, end)
            return
        state = _Pass(verify=False)
        yield from self._walk(state, wanted, start, end, with_data=True)
        self._finish(state)

    def _finish(self, state: _Pass) -> None:
        if state.damage is None:
            return
        self.damage = f"{self.path}: {state.damage}"
        if not self.tolerate_damage:
            raise FormatError(self.damage)

    def _indexed_messages(self, wanted: set[str] | None, start: int, end: int) -> Iterator[RawMessage]:
        ids = None if wanted is None else {c.id for c in self._channels.values() if c.topic in wanted}
        if ids is not None and not ids:
            return
        chunks = [
            c
            for c in self._chunk_indexes
            if c.message_end_time >= start
            and c.message_start_time < end
            and (ids is None or not c.message_index_offsets or not ids.isdisjoint(c.message_index_offsets))
        ]
        chunks.sort(key=lambda c: (c.message_start_time, c.chunk_start_offset))
        heap: list[tuple[int, int, int, list[tuple[int, ...]], bytes]] = []
        k = 0
        while True:
            while k < len(chunks) and (not heap or chunks[k].message_start_time <= heap[0][0]):
                loaded = self._load_indexed_chunk(chunks[k], ids, start, end)
                if loaded is not None and loaded[0]:
                    heapq.heappush(heap, (loaded[0][0][0], k, 0, loaded[0], loaded[1]))
                k += 1
            if not heap:
                return
            _, order, i, items, data = heap[0]
            yield self._raw(items[i], data)
            if i + 1 < len(items):
                heapq.heapreplace(heap, (items[i + 1][0], order, i + 1, items, data))
            else:
                heapq.heappop(heap)

    def _load_indexed_chunk(
        self, index: rec.ChunkIndexRecord, ids: set[int] | None, start: int, end: int
    ) -> tuple[list[tuple[int, ...]], bytes | memoryview] | None:
        at = index.chunk_start_offset
        try:
            too_big = record_limit_text(index.chunk_length)
            if too_big:
                raise _Damage(f"Chunk record at byte {at}: {too_big}")
            raw = self._read_at(at, index.chunk_length)
            opcode, length = rec.RECORD_HEAD.unpack_from(raw)
            if opcode != rec.CHUNK:
                raise _Damage(
                    f"ChunkIndex points to byte {at}, which holds a {rec.record_name(opcode)} record"
                )
            return self._chunk_messages(
                memoryview(raw)[9 : 9 + length], at, ids, None, start, end, _Pass(False)
            )
        except _Damage as exc:
            self.damage = f"{self.path}: {exc}"
            if not self.tolerate_damage:
                raise FormatError(self.damage) from None
            return None

    def _raw(self, item: tuple[int, ...], data: bytes | memoryview) -> RawMessage:
        log_time, _, channel_id, publish, sequence, a, b = item
        ch = self._channels[channel_id]
        schema = self._schemas.get(ch.schema_id)
        if schema is None:
            return RawMessage(
                ch.topic, "", "", ch.message_encoding, log_time, publish, sequence, bytes(data[a:b]),
                channel_id,
            )
        return RawMessage(
            ch.topic,
            schema.name,
            schema.encoding,
            ch.message_encoding,
            log_time,
            publish,
            sequence,
            bytes(data[a:b]),
            channel_id,
            schema.data,
        )

    def _chunk_messages(
        self,
        body: memoryview,
        at: int,
        ids: set[int] | None,
        wanted: set[str] | None,
        start: int,
        end: int,
        state: _Pass,
    ) -> tuple[list[tuple[int, ...]], bytes | memoryview]:
        """Decompress and check one Chunk record; its wanted messages sorted by log time, and the data."""
        try:
            head = rec.parse_chunk_header(body)
        except rec.RecordError as exc:
            raise _Damage(f"malformed Chunk record at byte {at}: {exc}") from None
        state.chunks += 1
        state.compression[head.compression or "none"] = (
            state.compression.get(head.compression or "none", 0) + 1
        )
        data = _decompress(head, body[head.records_at : head.records_at + head.records_size], at)
        if head.uncompressed_crc:
            crc = crc32(data)
            if crc != head.uncompressed_crc:
                raise _Damage(
                    f"CRC mismatch in Chunk record at byte {at} "
                    f"(stored 0x{head.uncompressed_crc:08x}, computed 0x{crc:08x})"
                )
        items: list[tuple[int, ...]] = []
        channels = self._channels
        pos, n = 0, len(data)
        unpack_head, unpack_msg = rec.RECORD_HEAD.unpack_from, rec.MESSAGE_HEAD.unpack_from
        try:
            while pos < n:
                if n - pos < 9:
                    raise rec.RecordError(f"record header cut off at uncompressed byte {pos}")
                opcode, length = unpack_head(data, pos)
                b = pos + 9
                e = b + length
                if e > n:
                    raise rec.RecordError(
                        f"{rec.record_name(opcode)} record at uncompressed byte {pos} "
                        f"runs past the chunk's end"
                    )
                if opcode == rec.MESSAGE:
                    if length < 22:
                        raise rec.RecordError(f"Message record at uncompressed byte {pos} is too short")
                    cid, seq, log_time, publish = unpack_msg(data, b)
                    ch = channels.get(cid)
                    if ch is None:
                        raise rec.RecordError(
                            f"Message at uncompressed byte {pos} refers to channel {cid}, "
                            f"which no earlier Channel record defines"
                        )
                    if (
                        start <= log_time < end
                        and (ids is None or cid in ids)
                        and (wanted is None or ch.topic in wanted)
                    ):
                        items.append((log_time, pos, cid, publish, seq, b + 22, e))
                elif opcode == rec.SCHEMA:
                    s = rec.parse_schema(data[b:e])
                    self._schemas[s.id] = s
                elif opcode == rec.CHANNEL:
                    c = rec.parse_channel(data[b:e])
                    channels[c.id] = c
                pos = e
        except rec.RecordError as exc:
            raise _Damage(f"in Chunk record at byte {at}: {exc}") from None
        items.sort()
        return items, data

    def _walk(
        self,
        state: _Pass,
        wanted: set[str] | None,
        start: int,
        end: int,
        with_data: bool,
        progress: Progress | None = None,
    ) -> Iterator[RawMessage | tuple[int, int, int] | None]:
        """Records in file order; yields messages (RawMessage, or (channel, log time, size) without data).

        Stops at the footer or at the first damage, which it leaves in `state.damage`.
        """
        size = self.size
        pos = len(rec.MAGIC)
        first = True
        try:
            while True:
                if pos == size:
                    raise _Damage(
                        f"ends at byte {size} without a Footer record: the writer did not finish "
                        f"(killed or still writing); readable up to byte {state.good_end}"
                    )
                if size - pos < 9:
                    raise _Damage(
                        f"truncated at byte {size}: {size - pos} stray bytes at byte {pos}, "
                        f"a record header needs 9"
                    )
                head = self._pread(pos, 9)
                opcode, length = rec.RECORD_HEAD.unpack(head)
                name = rec.record_name(opcode)
                if length > size - pos - 9:
                    if self.summary_note is None:  # the footer and summary at the end read fine: full length
                        raise _Damage(
                            f"malformed {name} record at byte {pos}: its length {length} runs past the end "
                            f"of the file ({size} bytes)"
                        )
                    raise _Damage(
                        f"truncated at byte {size}: {name} record at byte {pos} needs "
                        f"{9 + length} bytes, {size - pos} remain"
                    )
                if first and opcode != rec.HEADER:
                    raise _Damage(f"the first record (byte {pos}) is a {name}, not a Header")
                too_big = record_limit_text(length)
                if too_big:
                    raise _Damage(f"{name} record at byte {pos}: {too_big}")
                first = False
                body = self._pread(pos + 9, length)
                at = pos
                pos += 9 + length
                if state.verify and opcode != rec.FOOTER:
                    if opcode == rec.DATA_END:
                        stored = rec.parse_data_end(body)
                        if stored and stored != state.crc:
                            raise _Damage(
                                f"data section CRC mismatch (DataEnd at byte {at} stores "
                                f"0x{stored:08x}, computed 0x{state.crc:08x})"
                            )
                    state.crc = crc32(body, crc32(head, state.crc))
                try:
                    if opcode == rec.CHUNK:
                        items, data = self._chunk_messages(
                            memoryview(body), at, None, wanted, start, end, state
                        )
                        for item in items:
                            if with_data:
                                yield self._raw(item, data)
                            else:
                                yield (item[2], item[0], item[6] - item[5])
                    elif opcode == rec.MESSAGE:
                        if length < 22:
                            raise rec.RecordError("too short for a Message")
                        cid, seq, log_time, publish = rec.MESSAGE_HEAD.unpack_from(body)
                        ch = self._channels.get(cid)
                        if ch is None:
                            raise rec.RecordError(
                                f"refers to channel {cid}, which no earlier Channel record defines"
                            )
                        if start <= log_time < end and (wanted is None or ch.topic in wanted):
                            item = (log_time, 0, cid, publish, seq, 22, length)
                            yield self._raw(item, body) if with_data else (cid, log_time, length - 22)
                    elif opcode == rec.SCHEMA:
                        s = rec.parse_schema(body)
                        self._schemas[s.id] = s
                    elif opcode == rec.CHANNEL:
                        c = rec.parse_channel(body)
                        self._channels[c.id] = c
                    elif opcode == rec.HEADER:
                        state.profile, state.library = rec.parse_header(body)
                    elif opcode == rec.METADATA:
                        mname, mdata = rec.parse_metadata(body)
                        state.metadata.append(MetadataInfo(mname, mdata, at))
                    elif opcode == rec.ATTACHMENT:
                        a = rec.parse_attachment(body)
                        if a.crc and a.crc != a.computed_crc:
                            raise _Damage(
                                f"CRC mismatch in Attachment record at byte {at} "
                                f"(stored 0x{a.crc:08x}, computed 0x{a.computed_crc:08x})"
                            )
                        state.attachments.append(
                            AttachmentInfo(a.name, a.media_type, a.log_time, a.create_time, a.data_size, at)
                        )
                    elif opcode == rec.STATISTICS:
                        state.statistics = rec.parse_statistics(body)
                        state.statistics_at = at
                    elif opcode == rec.MESSAGE_INDEX:
                        rec.parse_message_index(body)  # the indexed reader relies on it
                    elif opcode == 0:
                        raise rec.RecordError("opcode 0x00 is reserved, not a record (zeroed bytes?)")
                    elif opcode == rec.DATA_END:
                        state.summary_start = pos
                    elif opcode == rec.FOOTER:
                        self._check_footer(state, rec.parse_footer(body), head, body, at, pos)
                        state.good_end = pos + len(rec.MAGIC)
                        return
                except rec.RecordError as exc:
                    raise _Damage(f"malformed {name} record at byte {at}: {exc}") from None
                state.good_end = pos
                if progress is not None:
                    progress.update(1 if opcode == rec.CHUNK else 0, 9 + length)
        except _Damage as exc:
            state.damage = str(exc)

    def _check_footer(
        self, state: _Pass, footer: rec.FooterRecord, head: bytes, body: bytes, at: int, pos: int
    ) -> None:
        state.footer_at = at
        tail = self._pread(pos, len(rec.MAGIC))
        if tail != rec.MAGIC:
            raise _Damage(f"no closing magic after the Footer record at byte {at}")
        if state.verify and footer.summary_crc:
            start = footer.summary_start or at
            crc = crc32((head + body)[: rec.FOOTER_SIZE - 4], crc32(self._pread(start, at - start)))
            if crc != footer.summary_crc:
                raise _Damage(
                    f"summary CRC mismatch (Footer at byte {at} stores 0x{footer.summary_crc:08x}, "
                    f"computed 0x{crc:08x})"
                )

    # -- the full pass ---------------------------------------------------------------------------

    def scan(self, progress: Progress | None = None) -> ScanReport:
        """Read every record once, checking CRCs and layout: statistics per channel and the first damage."""
        if self._scan is not None:
            return self._scan
        state = _Pass(verify=True)
        stats: dict[int, ChannelInfo] = {}
        report = ScanReport(self.path, self.size)
        for cid, log_time, nbytes in self._walk(
            state, None, 0, _FAR_FUTURE, with_data=False, progress=progress
        ):
            info = stats.get(cid)
            if info is None:
                ch = self._channels[cid]
                schema = self._schemas.get(ch.schema_id)
                info = stats[cid] = ChannelInfo(
                    ch.topic,
                    schema.name if schema else "",
                    ch.message_encoding,
                    schema_encoding=schema.encoding if schema else "",
                    channel_id=cid,
                )
            info.count += 1
            info.bytes += nbytes
            if info.first_ns is None or log_time < info.first_ns:
                info.first_ns = log_time
            if info.last_ns is None or log_time > info.last_ns:
                info.last_ns = log_time
        for cid, ch in self._channels.items():
            if cid not in stats:
                schema = self._schemas.get(ch.schema_id)
                stats[cid] = ChannelInfo(
                    ch.topic,
                    schema.name if schema else "",
                    ch.message_encoding,
                    schema_encoding=schema.encoding if schema else "",
                    channel_id=cid,
                )
        report.channels = [stats[cid] for cid in sorted(stats)]
        report.message_count = sum(c.count for c in report.channels)
        firsts = [c.first_ns for c in report.channels if c.first_ns is not None]
        lasts = [c.last_ns for c in report.channels if c.last_ns is not None]
        report.first_ns = min(firsts) if firsts else None
        report.last_ns = max(lasts) if lasts else None
        report.profile, report.library = state.profile, state.library
        report.metadata, report.attachments = state.metadata, state.attachments
        report.chunks, report.compression = state.chunks, state.compression
        report.has_footer = state.footer_at is not None
        # The walk stops at damage; a summary that was read from the file's end still counts.
        report.has_summary = self.summary_note is None or (
            state.summary_start is not None
            and state.footer_at is not None
            and state.footer_at > state.summary_start
        )
        report.read_up_to = state.good_end
        report.damage = state.damage
        if report.damage is None and state.statistics is not None:
            st = state.statistics
            if st.message_count != report.message_count:
                report.damage = (
                    f"Statistics record at byte {state.statistics_at} counts {st.message_count} "
                    f"messages, the data section holds {report.message_count}"
                )
        if report.damage is not None:
            report.damage = f"{self.path}: {report.damage}"
        self._scan = report
        return report

    # -- lifetime --------------------------------------------------------------------------------

    def close(self) -> None:
        """Close the file."""
        self._file.close()

    def __enter__(self) -> McapReader:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def _decompress(head: rec.ChunkHeader, data: memoryview, at: int) -> bytes | memoryview:
    """The records of a chunk, uncompressed; _Damage naming the chunk's offset when that fails.

    The declared uncompressed size is checked against the record limit (limits.py) before anything is
    allocated, and no decompressor may produce more than it: a zstd frame that declares another size
    is refused unread, an lz4 frame is inflated up to the declared size and no further.
    An uncompressed chunk comes back as the view it was given: each message's bytes are copied once,
    when they are handed out, not the whole chunk first.
    """
    too_big = record_limit_text(head.uncompressed_size)
    if too_big:
        raise _Damage(f"Chunk record at byte {at}: uncompressed {too_big}")
    try:
        out: bytes | memoryview
        if head.compression == "":
            out = data
        elif head.compression == "zstd":
            import zstandard

            declared = zstandard.frame_content_size(data)
            if declared >= 0 and declared != head.uncompressed_size:
                raise _Damage(
                    f"Chunk record at byte {at}: its zstd frame declares {declared} bytes, "
                    f"its header {head.uncompressed_size}"
                )
            out = zstandard.ZstdDecompressor().decompress(data, max_output_size=head.uncompressed_size)
        elif head.compression == "lz4":
            import lz4.frame

            inflater = lz4.frame.LZ4FrameDecompressor()
            out = inflater.decompress(bytes(data), max_length=head.uncompressed_size + 1)
        else:
            raise _Damage(
                f"Chunk record at byte {at} uses compression {head.compression!r}, which is unsupported"
            )
    except _Damage:
        raise
    except Exception as exc:
        raise _Damage(
            f"Chunk record at byte {at}: {head.compression} data does not decompress ({exc})"
        ) from None
    if len(out) > head.uncompressed_size:
        raise _Damage(
            f"Chunk record at byte {at} decompresses to more than the {head.uncompressed_size} bytes "
            f"its header says"
        )
    if len(out) != head.uncompressed_size:
        raise _Damage(
            f"Chunk record at byte {at} decompresses to {len(out)} bytes, "
            f"its header says {head.uncompressed_size}"
        )
    return out


def read_all(path: str | os.PathLike[str], topics: Iterable[str] | None = None) -> list[Any]:
    """Decode every message of `topics` in log-time order (small files and tests)."""
    with McapReader(path) as reader:
        return [decode(m) for m in reader.messages(topics)]
