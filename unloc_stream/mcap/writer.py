"""McapWriter: crash-safe MCAP output (`X.partial` renamed on success; chunks flushed at least every 1 s)."""

from __future__ import annotations

import contextlib
import importlib.util
import json
import math
import os
import stat
import threading
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from types import ModuleType, SimpleNamespace, TracebackType
from typing import Any

import mcap.writer as package_writer
import zstandard
from deflate import crc32
from google.protobuf.message import Message as ProtobufMessage

from unloc_stream.errors import ConfigError, OutputError, UnlocError
from unloc_stream.mcap import foxglove_msgs, schemas
from unloc_stream.mcap.write_behind import WriteBehindFile

PARTIAL_SUFFIX = ".partial"
DEFAULT_CHUNK_SIZE = 4 * 1024 * 1024
# Bytes of a Message record besides its data: opcode, length, channel id, sequence, log and publish time.
MESSAGE_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8
LIBRARY = "unloc-0.1.0"

DEFAULT_ZSTD_LEVEL = 3
"""zstd's own default, the level the mcap Writer always used."""
ZSTD_LEVELS = range(-7, zstandard.MAX_COMPRESSION_LEVEL + 1)


class _ZstdAtWriterLevel:
    """Stands in for `zstandard` in the mcap Writer, which compresses each chunk with
    `zstandard.compress(data)`: level 3 and a new compression context per chunk. Here each McapWriter
    chooses its level (the live recorder's must keep up with the sensors), and one compressor per
    thread and level is reused (13 % faster at level 3 on 4 MiB chunks). The bytes are zstd's own.
    """

    def __init__(self) -> None:
        self._local = threading.local()

    def compress(self, data: bytes) -> bytes:
        local = self._local
        level = getattr(local, "level", DEFAULT_ZSTD_LEVEL)
        compressors = local.__dict__.setdefault("compressors", {})
        if level not in compressors:
            compressors[level] = zstandard.ZstdCompressor(level=level)
        return compressors[level].compress(data)

    @contextlib.contextmanager
    def level(self, level: int) -> Iterator[None]:
        """Compress at `level` what this thread's mcap Writer calls finish meanwhile."""
        before = getattr(self._local, "level", DEFAULT_ZSTD_LEVEL)
        self._local.level = level
        try:
            yield
        finally:
            self._local.level = before


_ZSTD = _ZstdAtWriterLevel()


def _private_writer_module() -> ModuleType:
    """A private instance of the mcap package's `mcap.writer` module, loaded from the package's own file,
    whose chunk checksum and zstd are this module's, so that `mcap.writer` itself stays as the package
    made it for every other user in the process.

    The mcap Writer checksums every chunk with `zlib.crc32`, which it looks up as a module global, at
    about 1.4 GB/s here: 0.9 s of the writing process's CPU for a 10 s Oxford drive; libdeflate's CRC-32
    gives the same values at 7 GB/s. It compresses with `zstandard.compress` (level 3, a new context per
    chunk); `_ZSTD` gives each McapWriter its level and reuses one compressor per thread and level."""
    spec = importlib.util.spec_from_file_location("mcap._unloc_writer", package_writer.__file__)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.zlib = SimpleNamespace(crc32=crc32)  # type: ignore[attr-defined]
    module.zstandard = _ZSTD  # type: ignore[attr-defined]
    return module


_LIBRARY_WRITER = _private_writer_module()
Writer = _LIBRARY_WRITER.Writer
CompressionType = _LIBRARY_WRITER.CompressionType
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


def check_zstd_level(level: int, what: str = "zstd level") -> int:
    """`level` if zstd has it (negative ones are faster, compress less), else UnlocError naming `what`."""
    if level not in ZSTD_LEVELS:
        raise ConfigError(f"{what} {level}: must be within {ZSTD_LEVELS[0]}..{ZSTD_LEVELS[-1]}")
    return level


def check_zstd_option(compression: str, level: int | None) -> None:
    """UnlocError for a --zstd-level given with another compression, or one zstd does not have."""
    if level is None:
        return
    if compression != "zstd":
        raise ConfigError(f"--zstd-level {level} is for --compression zstd, not {compression}")
    check_zstd_level(level, "--zstd-level")


def partial_path(path: str | os.PathLike[str]) -> Path:
    """The file a writer of `path` writes to until it closes: `path` + `.partial`."""
    p = Path(path)
    return p.with_name(p.name + PARTIAL_SUFFIX)


def refuse_existing(path: Path, force: bool, alternative: str = "") -> None:
    """UnlocError when `path` exists and --force was not given: no command replaces a file unasked.
    With --force the `.partial` a killed writer of `path` left is removed, so a new writer can start."""
    if path.exists() and not force:
        raise OutputError(f"{path}: exists (use --force to replace it{alternative})")
    if force:
        partial_path(path).unlink(missing_ok=True)


def check_new_mcap(path: Path, force: bool) -> Path:
    """UnlocError unless `path` can take a new MCAP file: it ends in .mcap (so no source file, a
    `radar.timestamps` say, is replaced by mistake), lies in a writable folder, is not a folder and,
    unless `force`, neither exists nor has the `.partial` of a writer that did not finish (a killed
    recorder's is the only copy of its recording) or that still runs."""
    path = Path(path)
    if path.suffix != ".mcap":
        raise OutputError(f"{path}: output must end in .mcap")
    check_writable_dir(path)  # a folder of that name: "is a directory", not "exists (use --force)"
    unfinished = partial_path(path)
    if unfinished.exists() and not force:
        raise OutputError(f"{unfinished}: left by a writer that did not finish, or one still running "
                         f"(`unloc info` reads it); move it away or use --force to replace it")
    refuse_existing(path, force)
    return path


def check_writable_dir(path: Path) -> None:
    """UnlocError naming the directory when `path`'s directory is missing, not a directory or read-only."""
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.exists():
        raise OutputError(f"{path}: cannot write: directory {parent} does not exist")
    if not parent.is_dir():
        raise OutputError(f"{path}: cannot write: {parent} is not a directory")
    if path.is_dir():
        raise OutputError(f"{path}: cannot write: it is a directory")
    # A directory without any write bit is read-only by intent, even for root (who bypasses permissions).
    if not os.access(parent, os.W_OK | os.X_OK) or not parent.stat().st_mode & (
        stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH
    ):
        raise OutputError(f"{path}: cannot write: directory {parent} is read-only")


class McapWriter:
    """Write typed messages (Foxglove protobuf, the project's JSON) and raw bytes to one MCAP file.

    One channel per topic, created on its first message. A chunk is closed when it holds `chunk_size`
    bytes or `flush_interval_s` after its first message (also when no further message arrives), and
    the file is flushed then: a killed process leaves a file readable up to that point. A background
    thread fsyncs after each closed chunk, also in size-only mode, so the disk writes overlap the work.
    With `write_behind` (size-only mode only: a closed chunk may still be on its way to the OS) a thread
    of its own writes the file, so that the next chunk is built while the last is copied out.
    On an error (and `abort`) the partial file is removed, so no partial output is left; with
    `keep_partial` (a live recording, which cannot be made again) it stays, readable up to its last flush.
    Thread-safe: a lock guards every write.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        flush_interval_s: float | None = 1.0,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str = "zstd",
        validate_json: bool = True,
        profile: str = "",
        zstd_level: int = DEFAULT_ZSTD_LEVEL,
        write_behind: bool = False,
        keep_partial: bool = False,
        ordered_chunks: bool = False,
    ) -> None:
        if compression not in COMPRESSIONS:
            raise ConfigError(f"unknown MCAP compression {compression!r} (use {', '.join(COMPRESSIONS)})")
        check_zstd_level(zstd_level)
        self.zstd_level = int(zstd_level)
        if flush_interval_s is not None and flush_interval_s <= 0:
            raise ConfigError(f"flush_interval_s must be > 0 or None (size-only), got {flush_interval_s}")
        if write_behind and flush_interval_s is not None:
            raise OutputError("write_behind needs size-only chunks (flush_interval_s=None)")
        self.path = Path(path)
        self.partial = partial_path(self.path)
        # None: chunks close on size alone, so the output depends on the input only (deterministic).
        self.flush_interval_s = math.inf if flush_interval_s is None else float(flush_interval_s)
        self.chunk_size = int(chunk_size)
        self.validate_json = validate_json
        check_writable_dir(self.path)
        try:
            # Created exclusively: two writers of one file must not write into one .partial.
            self._file: Any = (  # kept open for the writer's lifetime
                WriteBehindFile(self.partial) if write_behind else open(self.partial, "xb")  # noqa: SIM115
            )
        except FileExistsError:
            raise OutputError(f"{self.partial}: exists: another writer of {self.path.name} is running, "
                              "or one "
                             f"was killed; remove it (or give the command --force)") from None
        except OSError as exc:
            raise OutputError(f"{self.partial}: cannot create: {exc.strerror}") from None
        self._lock = threading.Lock()
        # The mcap Writer never closes chunks by itself; this class decides when (size or age).
        self._mcap = Writer(
            self._file, chunk_size=1 << 62, compression=COMPRESSIONS[compression], use_summary_offsets=False
        )
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._channels: dict[str, tuple[int, str, str]] = {}
        self.counts: dict[str, int] = {}
        self._chunk_bytes = 0
        self._chunk_last_log = -1
        self.ordered_chunks = ordered_chunks
        """Start a new chunk for a message earlier than its chunk's latest, so that within a chunk log times
        never go back (a recorder, whose messages arrive out of order); off, chunks close on size and age."""
        self._chunk_t0: float | None = None
        self._need_sync = False
        self._closed = False
        self.keep_partial = keep_partial
        self._error: BaseException | None = None
        try:
            self._mcap.start(profile=profile, library=LIBRARY)
            self._file.flush()
        except OSError as exc:
            self._discard()
            raise OutputError(f"{self.partial}: cannot write: {exc.strerror}") from None
        self._stop = threading.Event()
        self._flusher = threading.Thread(
            target=self._flush_loop, name=f"mcap-flush:{self.path.name}", daemon=True
        )
        # Also in size-only mode: syncing each closed chunk in the background spreads the disk writes
        # over the run instead of leaving them all to the final fsync.
        self._flusher.start()

    # -- writing ---------------------------------------------------------------------------------

    def write(
        self,
        topic: str,
        schema_name: str,
        message: ProtobufMessage | Mapping[str, Any],
        log_time_ns: int,
        publish_time_ns: int | None = None,
        sequence: int | None = None,
    ) -> None:
        """Write a Foxglove protobuf message, or a JSON message (a dict checked against schemas/<name>.json).

        `publish_time_ns` defaults to the log time, `sequence` to the channel's message counter.
        """
        entry = self._channels.get(topic)
        if isinstance(message, ProtobufMessage):
            if message.DESCRIPTOR.full_name != schema_name:
                raise OutputError(f"{topic}: message is {message.DESCRIPTOR.full_name}, not {schema_name}")
            data = message.SerializeToString()
            if entry is None:
                entry = self._open_channel(
                    topic,
                    schema_name,
                    foxglove_msgs.SCHEMA_ENCODING,
                    foxglove_msgs.schema_data(schema_name),
                    foxglove_msgs.MESSAGE_ENCODING,
                )
        elif isinstance(message, Mapping):
            if self.validate_json:
                schemas.validate(schema_name, message)
            data = json.dumps(message, separators=(",", ":"), allow_nan=False).encode()
            if entry is None:
                entry = self._open_channel(
                    topic,
                    schema_name,
                    schemas.SCHEMA_ENCODING,
                    schemas.schema_bytes(schema_name),
                    schemas.MESSAGE_ENCODING,
                )
        else:
            raise OutputError(f"{topic}: cannot write a {type(message).__name__}; use write_raw for bytes")
        if entry[1] != schema_name:
            raise OutputError(f"{topic}: channel has schema {entry[1]}, message has {schema_name}")
        self._add(entry[0], topic, data, log_time_ns, publish_time_ns, sequence)

    def write_raw(
        self,
        topic: str,
        schema_name: str,
        message_encoding: str,
        schema_encoding: str,
        schema_data: bytes,
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        sequence: int = 0,
    ) -> None:
        """Write `data` unchanged on `topic` with the given schema (what a recorder received)."""
        entry = self._channels.get(topic)
        if entry is None:
            entry = self._open_channel(
                topic, schema_name, schema_encoding, bytes(schema_data), message_encoding
            )
        elif entry[1] != schema_name or entry[2] != message_encoding:
            raise OutputError(
                f"{topic}: channel has schema {entry[1]} ({entry[2]}), "
                f"message has {schema_name} ({message_encoding})"
            )
        self._add(entry[0], topic, data, log_time_ns, publish_time_ns, sequence)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """A metadata record: a name and a string -> string map (dataset facts, camera models)."""
        bad = [k for k, v in data.items() if not isinstance(k, str) or not isinstance(v, str)]
        if bad:
            raise ConfigError(f"metadata {name!r}: keys and values must be strings (bad key {bad[0]!r})")
        with self._lock:
            self._check_open()
            self._guard(self._mcap.add_metadata, name, dict(data))

    def add_attachment(
        self, name: str, data: bytes, media_type: str, log_time_ns: int = 0, create_time_ns: int | None = None
    ) -> None:
        """An attachment record (a file carried inside the MCAP, such as a calibration table)."""
        with self._lock:
            self._check_open()
            self._guard(
                self._mcap.add_attachment,
                int(log_time_ns if create_time_ns is None else create_time_ns),
                int(log_time_ns),
                name,
                media_type,
                bytes(data),
            )

    def _open_channel(
        self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes, message_encoding: str
    ) -> tuple[int, str, str]:
        if not topic.startswith("/"):
            raise OutputError(f"topic {topic!r} must start with '/'")
        with self._lock:
            self._check_open()
            entry = self._channels.get(topic)
            if entry is not None:
                return entry
            key = (schema_name, schema_encoding, schema_data)
            schema_id = self._schemas.get(key)
            if schema_id is None:
                schema_id = self._guard(self._mcap.register_schema, schema_name, schema_encoding, schema_data)
                self._schemas[key] = schema_id
            channel_id = self._guard(self._mcap.register_channel, topic, message_encoding, schema_id)
            entry = (channel_id, schema_name, message_encoding)
            self._channels[topic] = entry
            self.counts[topic] = 0
            return entry

    def _add(
        self,
        channel_id: int,
        topic: str,
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int | None,
        sequence: int | None,
    ) -> None:
        log_time = int(log_time_ns)
        publish = log_time if publish_time_ns is None else int(publish_time_ns)
        if log_time < 0 or publish < 0:
            raise OutputError(f"{topic}: negative time (log {log_time}, publish {publish})")
        with self._lock:
            self._check_open()
            if self.ordered_chunks and self._chunk_t0 is not None and log_time < self._chunk_last_log:
                self._close_chunk()  # within a chunk log times never go back (streaming readers)
            self._chunk_last_log = max(self._chunk_last_log, log_time)
            count = self.counts[topic]
            self._guard(
                self._mcap.add_message,
                channel_id,
                log_time,
                data,
                publish,
                count if sequence is None else int(sequence),
            )
            self.counts[topic] = count + 1
            now = time.monotonic()
            if self._chunk_t0 is None:
                self._chunk_t0 = now
            self._chunk_bytes += len(data) + MESSAGE_OVERHEAD
            if self._chunk_bytes >= self.chunk_size or now - self._chunk_t0 >= self.flush_interval_s:
                self._close_chunk()

    # -- chunks and durability -------------------------------------------------------------------

    def _close_chunk(self) -> None:
        """Write the open chunk and its message indexes and hand them to the OS (lock held)."""
        with _ZSTD.level(self.zstd_level):
            self._guard(self._mcap.flush)
        self._chunk_bytes = 0
        self._chunk_t0 = None
        self._chunk_last_log = -1
        self._need_sync = True

    def _flush_loop(self) -> None:
        tick = min(0.25, self.flush_interval_s / 4)
        while not self._stop.wait(tick):
            with self._lock:
                if self._closed or self._error is not None:
                    return
                if self._chunk_t0 is not None and time.monotonic() - self._chunk_t0 >= self.flush_interval_s:
                    try:
                        self._close_chunk()
                    except UnlocError:
                        return
                sync, self._need_sync = self._need_sync, False
                fd = self._file.fileno()
            if sync:
                try:
                    os.fsync(fd)
                except OSError:
                    return

    def _guard(self, fn: Any, *args: Any) -> Any:
        """Run an mcap Writer call; an OSError (disk full, I/O error) becomes UnlocError naming the file."""
        try:
            return fn(*args)
        except OSError as exc:
            self._error = exc
            raise OutputError(self._failure()) from None

    def _failure(self) -> str:
        """The one line of a failed write: the same whichever thread (a write, the flusher) met it first."""
        exc = self._error
        return f"{self.partial}: write failed: {getattr(exc, 'strerror', None) or exc}"

    def _check_open(self) -> None:
        if self._closed:
            raise OutputError(f"{self.path}: writer is closed")
        if self._error is not None:
            raise OutputError(self._failure())

    # -- finishing -------------------------------------------------------------------------------

    def close(self) -> Path:
        """Finish the summary, fsync and rename `X.partial` to `X`; on failure remove the partial file
        (unless `keep_partial`)."""
        if self._closed:
            return self.path
        self._stop_flusher()
        with self._lock:
            try:
                self._check_open()
                with _ZSTD.level(self.zstd_level):
                    self._guard(self._mcap.finish)
                self._guard(self._file.drain if isinstance(self._file, WriteBehindFile) else self._file.flush)
                os.fsync(self._file.fileno())
                self._file.close()
                os.replace(self.partial, self.path)
            except OSError as exc:
                self._discard()
                raise OutputError(f"{self.path}: cannot finish: {exc.strerror or exc}") from None
            except BaseException:
                self._discard()
                raise
            self._closed = True
        return self.path

    def abort(self) -> None:
        """Stop writing and remove the partial file (with `keep_partial`: leave it as its last flush did)."""
        if self._closed:
            return
        self._stop_flusher()
        with self._lock:
            self._discard()

    def _stop_flusher(self) -> None:
        self._stop.set()
        if self._flusher.is_alive() and self._flusher is not threading.current_thread():
            self._flusher.join()

    def _discard(self) -> None:
        self._closed = True
        with contextlib.suppress(OSError):
            self._file.close()
        if not self.keep_partial:
            with contextlib.suppress(FileNotFoundError):
                self.partial.unlink()

    def __enter__(self) -> McapWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
