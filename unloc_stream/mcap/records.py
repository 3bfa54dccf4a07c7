"""MCAP record layouts (opcodes, field order) and parsers of record bodies, per the MCAP specification."""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np
from deflate import crc32

MAGIC = b"\x89MCAP0\r\n"
RECORD_HEAD = struct.Struct("<BQ")
MESSAGE_HEAD = struct.Struct("<HIQQ")
FOOTER_SIZE = 1 + 8 + 8 + 8 + 4

HEADER, FOOTER, SCHEMA, CHANNEL, MESSAGE, CHUNK, MESSAGE_INDEX, CHUNK_INDEX = range(1, 9)
ATTACHMENT, ATTACHMENT_INDEX, STATISTICS, METADATA, METADATA_INDEX, SUMMARY_OFFSET, DATA_END = range(9, 16)

RECORD_NAMES = {
    HEADER: "Header",
    FOOTER: "Footer",
    SCHEMA: "Schema",
    CHANNEL: "Channel",
    MESSAGE: "Message",
    CHUNK: "Chunk",
    MESSAGE_INDEX: "MessageIndex",
    CHUNK_INDEX: "ChunkIndex",
    ATTACHMENT: "Attachment",
    ATTACHMENT_INDEX: "AttachmentIndex",
    STATISTICS: "Statistics",
    METADATA: "Metadata",
    METADATA_INDEX: "MetadataIndex",
    SUMMARY_OFFSET: "SummaryOffset",
    DATA_END: "DataEnd",
}


def record_name(opcode: int) -> str:
    """`Chunk` for 0x06; `0x42` for an opcode the specification does not define (callers add "record")."""
    return RECORD_NAMES.get(opcode, f"0x{opcode:02x}")


class RecordError(ValueError):
    """A record body that does not parse; the caller adds the file and the byte offset."""


class _Cursor:
    """Reads little-endian fields from a record body, raising RecordError past its end."""

    __slots__ = ("buf", "end", "pos")

    def __init__(self, buf: bytes | memoryview, pos: int = 0, end: int | None = None) -> None:
        self.buf = buf
        self.pos = pos
        self.end = len(buf) if end is None else end

    def take(self, n: int) -> int:
        start = self.pos
        if n < 0 or start + n > self.end:
            raise RecordError(
                f"field of {n} bytes at body offset {start} runs past the record end ({self.end})"
            )
        self.pos = start + n
        return start

    def u16(self) -> int:
        return struct.unpack_from("<H", self.buf, self.take(2))[0]

    def u32(self) -> int:
        return struct.unpack_from("<I", self.buf, self.take(4))[0]

    def u64(self) -> int:
        return struct.unpack_from("<Q", self.buf, self.take(8))[0]

    def raw(self, n: int) -> bytes:
        start = self.take(n)
        return bytes(self.buf[start : start + n])

    def string(self) -> str:
        try:
            return self.raw(self.u32()).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise RecordError(f"string is not UTF-8 ({exc.reason})") from None

    def string_map(self) -> dict[str, str]:
        size = self.u32()
        stop = self.pos + size
        if stop > self.end:
            raise RecordError(f"map of {size} bytes runs past the record end")
        out: dict[str, str] = {}
        while self.pos < stop:
            key = self.string()
            out[key] = self.string()
        return out


@dataclass(frozen=True, slots=True)
class SchemaRecord:
    """A Schema record: id, name, encoding and the schema bytes."""

    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True, slots=True)
class ChannelRecord:
    """A Channel record: id, schema id, topic, message encoding, metadata."""

    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


@dataclass(frozen=True, slots=True)
class ChunkHeader:
    """A Chunk record's fields before its records; `records_at` is the body offset of the records."""

    message_start_time: int
    message_end_time: int
    uncompressed_size: int
    uncompressed_crc: int
    compression: str
    records_size: int
    records_at: int


@dataclass(frozen=True, slots=True)
class ChunkIndexRecord:
    """A ChunkIndex record of the summary."""

    message_start_time: int
    message_end_time: int
    chunk_start_offset: int
    chunk_length: int
    message_index_offsets: dict[int, int]
    message_index_length: int
    compression: str
    compressed_size: int
    uncompressed_size: int


@dataclass(frozen=True, slots=True)
class AttachmentRecord:
    """An Attachment record without its data (`data_at`, `data_size` locate it in the body)."""

    log_time: int
    create_time: int
    name: str
    media_type: str
    data_size: int
    data_at: int
    crc: int
    computed_crc: int


@dataclass(frozen=True, slots=True)
class AttachmentIndexRecord:
    """An AttachmentIndex record of the summary."""

    offset: int
    length: int
    log_time: int
    create_time: int
    data_size: int
    name: str
    media_type: str


@dataclass(frozen=True, slots=True)
class StatisticsRecord:
    """The Statistics record of the summary."""

    message_count: int
    schema_count: int
    channel_count: int
    attachment_count: int
    metadata_count: int
    chunk_count: int
    message_start_time: int
    message_end_time: int
    channel_message_counts: dict[int, int] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class FooterRecord:
    """The Footer record: where the summary starts and its CRC."""

    summary_start: int
    summary_offset_start: int
    summary_crc: int


def parse_header(body: bytes | memoryview) -> tuple[str, str]:
    """(profile, library) of a Header record."""
    c = _Cursor(body)
    return c.string(), c.string()


def parse_schema(body: bytes | memoryview) -> SchemaRecord:
    """A Schema record's fields."""
    c = _Cursor(body)
    sid, name, encoding = c.u16(), c.string(), c.string()
    return SchemaRecord(sid, name, encoding, c.raw(c.u32()))


def parse_channel(body: bytes | memoryview) -> ChannelRecord:
    """A Channel record's fields."""
    c = _Cursor(body)
    cid, sid, topic, encoding = c.u16(), c.u16(), c.string(), c.string()
    return ChannelRecord(cid, sid, topic, encoding, c.string_map())


def parse_chunk_header(body: bytes | memoryview) -> ChunkHeader:
    """A Chunk record's fields up to (not including) its records."""
    c = _Cursor(body)
    start, end, usize, ucrc = c.u64(), c.u64(), c.u64(), c.u32()
    compression = c.string()
    size = c.u64()
    at = c.take(size)
    return ChunkHeader(start, end, usize, ucrc, compression, size, at)


def parse_chunk_index(body: bytes | memoryview) -> ChunkIndexRecord:
    """A ChunkIndex record's fields."""
    c = _Cursor(body)
    start, end, offset, length = c.u64(), c.u64(), c.u64(), c.u64()
    size = c.u32()
    stop = c.pos + size
    if stop > c.end:
        raise RecordError(f"message index offsets of {size} bytes run past the record end")
    offsets: dict[int, int] = {}
    while c.pos < stop:
        cid = c.u16()
        offsets[cid] = c.u64()
    return ChunkIndexRecord(start, end, offset, length, offsets, c.u64(), c.string(), c.u64(), c.u64())


def parse_attachment(body: bytes | memoryview) -> AttachmentRecord:
    """An Attachment record's fields; the CRC over the fields before it is computed for checking."""
    c = _Cursor(body)
    log_time, create_time, name, media_type = c.u64(), c.u64(), c.string(), c.string()
    size = c.u64()
    at = c.take(size)
    crc_at = c.pos
    crc = c.u32()
    return AttachmentRecord(
        log_time, create_time, name, media_type, size, at, crc, crc32(body[:crc_at]) if crc else 0
    )


def parse_attachment_index(body: bytes | memoryview) -> AttachmentIndexRecord:
    """An AttachmentIndex record's fields."""
    c = _Cursor(body)
    return AttachmentIndexRecord(c.u64(), c.u64(), c.u64(), c.u64(), c.u64(), c.string(), c.string())


def parse_metadata(body: bytes | memoryview) -> tuple[str, dict[str, str]]:
    """(name, map) of a Metadata record."""
    c = _Cursor(body)
    return c.string(), c.string_map()


def parse_metadata_index(body: bytes | memoryview) -> tuple[int, int, str]:
    """(offset, length, name) of a MetadataIndex record."""
    c = _Cursor(body)
    return c.u64(), c.u64(), c.string()


def parse_statistics(body: bytes | memoryview) -> StatisticsRecord:
    """The Statistics record's fields."""
    c = _Cursor(body)
    head = (c.u64(), c.u16(), c.u32(), c.u32(), c.u32(), c.u32(), c.u64(), c.u64())
    size = c.u32()
    stop = c.pos + size
    if stop > c.end:
        raise RecordError(f"channel message counts of {size} bytes run past the record end")
    counts: dict[int, int] = {}
    while c.pos < stop:
        cid = c.u16()
        counts[cid] = c.u64()
    return StatisticsRecord(*head, channel_message_counts=counts)


def parse_footer(body: bytes | memoryview) -> FooterRecord:
    """The Footer record's fields."""
    c = _Cursor(body)
    return FooterRecord(c.u64(), c.u64(), c.u32())


def parse_data_end(body: bytes | memoryview) -> int:
    """The data section CRC stored in a DataEnd record (0: not computed)."""
    return _Cursor(body).u32()


def parse_message_index(body: bytes | memoryview) -> np.ndarray:
    """(N, 2) uint64 array of (log_time, offset) of a MessageIndex record (channel id skipped)."""
    c = _Cursor(body)
    c.u16()
    size = c.u32()
    if size % 16:
        raise RecordError(f"message index entries of {size} bytes are not a multiple of 16")
    start = c.take(size)
    return np.frombuffer(body, dtype="<u8", count=size // 8, offset=start).reshape(-1, 2)
