"""The Chunk records of an MCAP file as the mcap package reads them, and the zstd level they were made at."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import zstandard


def chunk_offsets(path: Path) -> list[tuple[int, int]]:
    """(start, length) of every Chunk record, from the file's chunk index (the project's reader)."""
    from unloc_stream.mcap.reader import McapReader

    with McapReader(path) as r:
        return [(c.chunk_start_offset, c.chunk_length) for c in r._chunk_indexes]


def chunks(path: Path) -> list[Any]:
    """Every Chunk record of a file, read with the mcap package's stream reader (CRCs checked)."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as f:
        records = StreamReader(f, emit_chunks=True, validate_crcs=True).records
        return [r for r in records if isinstance(r, Chunk)]


def zstd_at(chunk: Any, level: int) -> bool:
    """Whether a chunk's bytes are exactly zstd's at `level` for its content."""
    return chunk.compression == "zstd" and chunk.data == zstandard.ZstdCompressor(level=level).compress(
        zstandard.decompress(chunk.data))
