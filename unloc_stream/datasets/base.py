"""The small interface every dataset converter implements, and the records it hands to the writer.

A dataset lists its sensor frames (`SourceFrame`: a file, a decoder name, a time), gives the small
messages it already holds (INS, GPS, odometry), its static transforms, metadata, attachments and the
pose source of the common ground truth. Decoding the frames and writing the file is shared code.
"""

from __future__ import annotations

import argparse
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

from unloc_stream.errors import UnlocError

if TYPE_CHECKING:
    from unloc_stream.groundtruth import Trajectory


@dataclass(frozen=True)
class SourceFrame:
    """One sensor frame to decode: `decoder` names its decoding function as "module:function"."""

    sensor: str
    topic: str
    timestamp_ns: int
    path: str
    decoder: str
    frame_id: str
    params: tuple[tuple[str, Any], ...] = ()


@dataclass(frozen=True)
class Message:
    """A message the dataset builds itself: a Foxglove protobuf message or a JSON dict."""

    topic: str
    schema: str
    payload: Any
    log_time_ns: int


@dataclass(frozen=True)
class StaticTransform:
    """The pose of `child` in `parent` (translation in m, quaternion x y z w)."""

    parent: str
    child: str
    translation: tuple[float, float, float]
    rotation_xyzw: tuple[float, float, float, float]


@dataclass(frozen=True)
class Attachment:
    """A file stored inside the MCAP (camera models, calibration files)."""

    name: str
    data: bytes
    media_type: str


@dataclass
class ConvertOptions:
    """The options every dataset understands, plus the dataset's own under `extra`."""

    sensors: tuple[str, ...] | None = None
    start_s: float = 0.0
    duration_s: float | None = None
    skip_bad: bool = False
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class Listing:
    """Everything a dataset found: frames in time order, small messages, calibration, ground truth."""

    frames: list[SourceFrame]
    messages: list[Message] = field(default_factory=list)
    transforms: list[StaticTransform] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: list[Attachment] = field(default_factory=list)
    trajectory: Trajectory | None = None
    skipped: list[str] = field(default_factory=list)


class Dataset(ABC):
    """A dataset layout: `name` on the command line, `layout` says what a source folder looks like."""

    name: ClassVar[str]
    layout: ClassVar[str]
    decode_in_workers: ClassVar[bool] = True
    """Whether decoding is worth decoder processes by default; False where a frame is nearly a copy
    (shipping it between processes would cost more than decoding it)."""

    def __init__(self, root: Path, options: ConvertOptions) -> None:
        self.root = Path(root)
        self.options = options

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """Add the dataset's own command-line options (none by default)."""
        return None

    @abstractmethod
    def list(self) -> Listing:
        """Scan the source folder; UnlocError naming the file and place on bad input."""


def require_sensor(options: ConvertOptions, sensor: str, dataset: str) -> None:
    """UnlocError when --sensors names something a single-sensor dataset does not have."""
    if options.sensors is None:
        return
    unknown = [s for s in options.sensors if s != sensor]
    if unknown:
        raise UnlocError(f"--sensors: {dataset} has only the sensor {sensor!r}, not {', '.join(unknown)}")


def reject(msg: str, skip_bad: bool, skipped: list[str]) -> None:
    """Raise UnlocError(msg); with --skip-bad record it in `skipped` instead (the caller skips the item)."""
    if not skip_bad:
        raise UnlocError(msg)
    skipped.append(msg)


def lidar_frames_in_window(
    options: ConvertOptions,
    rows: list[tuple[int, Path, int]],
    table: Path,
    decoder: str,
    skipped: list[str],
) -> list[SourceFrame]:
    """The `lidar` frames of (time_ns, scan path, table line) rows inside --start/--duration.

    A row naming a missing scan is an error naming the table and line, or, with --skip-bad, a skipped entry.
    """
    from unloc_stream import topics

    lo = rows[0][0] + round(options.start_s * 1e9)
    hi = None if options.duration_s is None else lo + round(options.duration_s * 1e9)
    frames = []
    for t, scan, lineno in rows:
        if not scan.is_file():
            msg = f"{table}: line {lineno}: names a missing file {scan}"
            reject(msg, options.skip_bad, skipped)
            continue
        if lo <= t and (hi is None or t < hi):
            frames.append(SourceFrame("lidar", topics.sensor_topic("lidar"), t, str(scan), decoder, "lidar"))
    return frames
