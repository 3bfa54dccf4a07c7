"""Conversion as a library call: `convert("oxford", src, out, ConvertSettings(...), OxfordSettings(...))`
lists the dataset folder, decodes its frames in parallel and writes one MCAP file in time order.

`ConvertSettings` holds what every dataset understands (sensors, time window, compression, ...); each
dataset's own settings are its `Dataset.settings_type`, so an option of one dataset cannot reach another.
The same input and settings give a byte-identical file: `unloc/convert.json` records the settings that
shape it, paths by name only.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from unloc_stream.errors import ConfigError, FormatError, InputError

if TYPE_CHECKING:
    from unloc_stream.datasets.base import Dataset, Listing
    from unloc_stream.datasets.pipeline import Summary


def default_jobs() -> int:
    """Decoder processes by default: one per core this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class ConvertSettings:
    """The settings every dataset's conversion takes; invalid values raise ConfigError naming the option."""

    sensors: str | None = None
    """Comma-separated sensors to convert (names or L1 L2 C1 C2 C3 R); None: all."""
    start: float = 0.0
    """Skip the first seconds (from the first frame of the selected sensors)."""
    duration: float | None = None
    """Convert only this many seconds."""
    skip_bad: bool = False
    """Skip bad frames or rows (counted in the summary) instead of stopping."""
    follow_links: bool = False
    """Read frames that symbolic links lead to outside the source folder."""
    jobs: int | None = None
    """Decoder processes besides the writing one (0: decode in the writing process); None: per dataset."""
    compression: Literal["zstd", "lz4", "none"] = "none"
    zstd_level: int | None = None
    chunk_size: int = 4 * 1024 * 1024
    max_gap: float = 1.0
    """A sample pairs frames at most this many seconds from the anchor frame (0: no limit)."""
    force: bool = False
    """Replace the output file if it exists."""
    quiet: bool = False

    def __post_init__(self) -> None:
        from unloc_stream.datasets.base import check_seconds
        from unloc_stream.mcap.writer import check_zstd_option

        if self.jobs is not None and self.jobs < 0:
            raise ConfigError(f"--jobs {self.jobs}: must be 0 (decode in the writing process) or more")
        if self.duration is not None:
            check_seconds("--duration", self.duration, "a finite number of seconds > 0", self.duration > 0)
        check_seconds("--start", self.start, "a finite number of seconds, 0 or more", self.start >= 0)
        check_seconds("--max-gap", self.max_gap, "a finite number of seconds, 0 (no limit) or more",
                      self.max_gap >= 0)
        if self.chunk_size < 1:
            raise ConfigError(f"--chunk-size {self.chunk_size}: must be at least 1 byte")
        if self.compression not in ("zstd", "lz4", "none"):
            raise ConfigError(f"--compression {self.compression}: use zstd, lz4 or none")
        check_zstd_option(self.compression, self.zstd_level)

    def sensor_names(self) -> tuple[str, ...] | None:
        """The --sensors list as names (None: all)."""
        if not self.sensors:
            return None
        return tuple(s.strip() for s in self.sensors.split(",") if s.strip())


FILE_OPTIONS = ("compression", "chunk_size")
"""Common settings that shape the file besides those recorded under their own names (and zstd_level
with zstd)."""


def recorded_options(settings: ConvertSettings, own: object) -> dict[str, object]:
    """The conversion's other settings for `unloc/convert.json`: those that shape the file (compression,
    chunk size, zstd's level with zstd) and the dataset's own, a path as its folder's or file's name (the
    bytes must not depend on where the data lies)."""
    from unloc_stream.datasets.base import source_path
    from unloc_stream.mcap.writer import DEFAULT_ZSTD_LEVEL

    values: dict[str, Any] = {key: getattr(settings, key) for key in FILE_OPTIONS}
    if settings.compression == "zstd":
        values["zstd_level"] = DEFAULT_ZSTD_LEVEL if settings.zstd_level is None else settings.zstd_level
    values.update(asdict(own))  # type: ignore[call-overload]
    return {key: source_path(value).name if isinstance(value, Path) else value
            for key, value in sorted(values.items())}


def check_times(listing: Listing, dataset: str) -> None:
    """FormatError when a frame or message lies outside the times a conversion can write (0..2^63-1 ns);
    the datasets check their own tables, this catches the rest before anything is written."""
    from unloc_stream.datasets.base import time_in_range

    frames, messages = listing.frames, listing.messages  # both in time order
    for frame in (frames[0], frames[-1]) if frames else ():
        if not time_in_range(frame.timestamp_ns):
            raise FormatError(f"{frame.path}: its time {frame.timestamp_ns} ns is outside the times a "
                              "conversion can write (0..2^63-1 ns)")
    for m in (messages[0], messages[-1]) if messages else ():
        if not time_in_range(m.log_time_ns):
            raise FormatError(f"{dataset}: a {m.topic} row at {m.log_time_ns} ns is outside the times a "
                              "conversion can write (0..2^63-1 ns)")


def dataset_settings(cls: type[Dataset], own: object | None) -> object:
    """The dataset's own settings: as given (of its type) or its defaults."""
    kind = cls.settings_type
    if own is None:
        return kind()
    if not isinstance(own, kind):
        raise ConfigError(f"{cls.name}: its settings are {kind.__name__}, got {type(own).__name__}")
    return own


def _listing(dataset: Dataset, src: Path, settings: ConvertSettings) -> Listing:
    """The dataset's frames and messages, its frame files checked; InputError when none is left."""
    from unloc_stream.datasets.base import check_frame_files

    try:
        listing = dataset.list()
    except ValueError as exc:  # a pose table that breaks the geometry (degenerate rotation, ...)
        raise FormatError(f"{src}: {exc}") from None
    listed = len(listing.frames)
    check_frame_files(listing, src, settings.follow_links, settings.skip_bad)
    if listed and not listing.frames:
        raise InputError(f"{src}: none of its {listed} frames is a file to convert (the first: "
                         f"{listing.skipped[-listed]})")
    return listing


def convert(dataset: str, src: str | Path, output: str | Path, settings: ConvertSettings | None = None,
            own: object | None = None) -> Summary:
    """Convert the dataset folder `src` into the MCAP file `output`; the summary of what was written.
    `own`: the dataset's own settings (e.g. OxfordSettings), its defaults when None."""
    from unloc_stream import frames
    from unloc_stream.datasets import get_dataset, heap
    from unloc_stream.datasets.base import Attachment, ConvertOptions, source_path
    from unloc_stream.datasets.pipeline import convert_listing
    from unloc_stream.mcap.writer import DEFAULT_ZSTD_LEVEL, check_new_mcap
    from unloc_stream.rig import Rig

    settings = settings or ConvertSettings()
    src, output = Path(src), Path(output)
    cls = get_dataset(dataset)
    own = dataset_settings(cls, own)
    check_new_mcap(output, settings.force)
    sensors = settings.sensor_names()
    options = ConvertOptions(sensors=sensors, start_s=settings.start, duration_s=settings.duration,
                             skip_bad=settings.skip_bad, own=own)
    heap.retain_freed_memory()  # the frames decoded or written here reuse their pages
    jobs = settings.jobs if settings.jobs is not None else (default_jobs() if cls.decode_in_workers else 0)
    listing = _listing(cls(src, options), src, settings)
    check_times(listing, dataset)
    frames.to_rep103(listing, listing.native or frames.REP103)
    # Always one attachment: what was converted and how (no wall-clock time, so the bytes stay the same).
    facts = {
        "dataset": dataset,
        "source": source_path(src).name,
        "sensors": list(sensors or []),
        "start_s": settings.start,
        "duration_s": settings.duration,
        "skip_bad": settings.skip_bad,
        "max_gap_s": settings.max_gap,
        "ground_truth": listing.trajectory.source if listing.trajectory else None,
        "options": recorded_options(settings, own),
        "rig": Rig.from_listing(listing).to_dict(),
    }
    listing.attachments.insert(
        0, Attachment("unloc/convert.json", json.dumps(facts, sort_keys=True).encode(), "application/json")
    )
    summary = convert_listing(
        listing, output, options, jobs=jobs, compression=settings.compression,
        zstd_level=DEFAULT_ZSTD_LEVEL if settings.zstd_level is None else settings.zstd_level,
        chunk_size=settings.chunk_size, max_gap_s=settings.max_gap, progress=not settings.quiet,
    )
    if not settings.quiet:
        for line in summary.lines():
            print(line, file=sys.stderr)
    if summary.samples == 0:
        why = ("no frame falls within the pose table's times (check --time-unit and the table)"
               if listing.trajectory is not None else "the source has no ground truth")
        print(f"unloc convert: warning: {output}: 0 samples, so nothing to train or score on: {why}",
              file=sys.stderr)
    return summary
