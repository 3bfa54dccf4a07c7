"""The small interface every dataset converter implements, and the records it hands to the writer.

A dataset lists its sensor frames (`SourceFrame`: a file, a decoder name, a time), gives the small
messages it already holds (INS, GPS, odometry), its static transforms, metadata, attachments and the
pose source of the common ground truth. Decoding the frames and writing the file is shared code.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from unloc_stream.errors import ConfigError, FormatError, InputError, UnlocError

if TYPE_CHECKING:
    from unloc_stream.datasets.groundtruth import Trajectory
    from unloc_stream.frames import NativeFrames
    from unloc_stream.progress import Progress

MAX_TIME_NS = 2**63 - 1
"""The latest time a conversion takes (the year 2262): MCAP's times are unsigned 64-bit, the ground truth's
int64, so a time must lie within 0..2^63-1 ns."""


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


@dataclass(frozen=True)
class NoSettings:
    """The settings of a dataset that has none of its own."""


@dataclass
class ConvertOptions:
    """The options every dataset understands, plus the dataset's own settings (its `settings_type`)."""

    sensors: tuple[str, ...] | None = None
    start_s: float = 0.0
    duration_s: float | None = None
    skip_bad: bool = False
    own: Any = None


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
    native: NativeFrames | None = None
    """The dataset's own world and vehicle frames (None: already REP-103); the converter turns them into
    `map` and `base_link` (unloc_stream.frames)."""


class Dataset(ABC):
    """A dataset layout: `name` on the command line, `layout` says what a source folder looks like."""

    name: ClassVar[str]
    layout: ClassVar[str]
    decode_in_workers: ClassVar[bool] = True
    """Whether decoding is worth decoder processes by default; False where a frame is nearly a copy
    (shipping it between processes would cost more than decoding it)."""
    settings_type: ClassVar[type] = NoSettings
    """The frozen dataclass of the dataset's own settings (defaults and checks); recorded in convert.json."""

    def __init__(self, root: Path, options: ConvertOptions) -> None:
        self.root = Path(root)
        """The source folder as given (messages name files under it as the user typed it)."""
        self.source = source_path(self.root)
        """The same folder as an absolute path, so that `.` has a name and a parent."""
        self.options = options
        self.settings = options.own if options.own is not None else self.settings_type()
        """The dataset's own settings."""

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """Add the dataset's own command-line options (none by default), each with the default
        argparse.SUPPRESS: `unloc convert` maps the given ones onto `settings_type` and refuses the rest."""
        return None

    @abstractmethod
    def list(self) -> Listing:
        """Scan the source folder; UnlocError naming the file and place on bad input."""


def present(path: Path) -> bool:
    """Whether an optional file of a layout (gps/ins.csv, a .timestamps file) is there: False when the
    name is absent, True for a regular file; UnlocError when the name is there but is no regular file
    (a folder, a FIFO, a device, a broken symbolic link), which would otherwise pass for absent."""
    import stat

    from unloc_stream.datasets.decoding import file_kind

    if not os.path.lexists(path):
        return False
    try:
        mode = os.stat(path).st_mode
    except OSError:
        raise InputError(f"{path}: a broken symbolic link (to {os.readlink(path)})") from None
    if not stat.S_ISREG(mode):
        raise InputError(f"{path}: {file_kind(mode)}, not a regular file")
    return True


def check_frame_files(listing: Listing, root: Path, follow_links: bool, skip_bad: bool) -> None:
    """Every frame's file is a regular, non-empty file inside the dataset folder (after symbolic links,
    unless `follow_links`): a FIFO would hang the conversion, a link to a device read forever, a link
    out of the folder embed a file the user did not mean to share, and an empty file is no frame.
    UnlocError naming the first that is not; with --skip-bad each is left out and named in `skipped`."""
    import stat

    from unloc_stream.datasets.decoding import file_kind

    inside = os.path.realpath(root)
    kept = []
    for frame in listing.frames:
        real = os.path.realpath(frame.path)
        why = None
        if not follow_links and os.path.commonpath([inside, real]) != inside:
            why = (f"leads to {real}, outside {root} (the converter reads only files inside the dataset "
                   f"folder; --follow-links reads it)")
        else:
            try:
                st = os.stat(frame.path)
            except OSError as exc:
                why = f"cannot read: {exc.strerror or exc}"
            else:
                if not stat.S_ISREG(st.st_mode):
                    why = f"{file_kind(st.st_mode)}, not a regular file"
                elif st.st_size == 0:
                    why = f"an empty file (0 bytes), not a {frame.sensor} frame"
        if why is None:
            kept.append(frame)
            continue
        reject(f"{frame.path}: {why}", skip_bad, listing.skipped)
    listing.frames = kept


def source_path(path: Path) -> Path:
    """`path` made absolute without following symlinks: `.` inside sequences/00 is .../sequences/00, so
    its name and parents are those of the folder (the name is what metadata records)."""
    return Path(os.path.abspath(path))


def check_number(option: str, value: float, rule: str, ok: bool) -> None:
    """UnlocError "OPTION VALUE: must be RULE" unless `value` is finite and `ok` (the option's own test)."""
    if not (math.isfinite(value) and ok):
        raise ConfigError(f"{option} {value}: must be {rule}")


def check_seconds(option: str, value: float, rule: str, ok: bool) -> None:
    """`check_number` for an option in seconds, which must also fit in the nanoseconds of a time."""
    check_number(option, value, rule, ok)
    check_number(option, value, f"{rule}, below 2^63 ns (292 years)", abs(value) * 1e9 <= MAX_TIME_NS)


def time_in_range(t_ns: int) -> bool:
    """Whether a time (ns) is one a conversion can write: within 0..MAX_TIME_NS."""
    return 0 <= t_ns <= MAX_TIME_NS


TIMES_TEXT = "the times a conversion can write (0..2^63-1 ns)"


def times_in_range(times: np.ndarray, unit_ns: int = 1) -> np.ndarray:
    """`time_in_range` of each of an integer array of times counted in units of `unit_ns` ns (1000: µs)."""
    return (times >= 0) & (times <= MAX_TIME_NS // unit_ns)


MAX_TABLE_NUMBER = 1e9
"""The largest magnitude of a number in a pose table (a length in m, an angle in rad): far beyond any real
value (a million km), and far below where float64 arithmetic on it stops making sense (1e300 squared)."""


def numbers_in_range(values: np.ndarray, lo: Any = -MAX_TABLE_NUMBER, hi: Any = MAX_TABLE_NUMBER
                     ) -> np.ndarray:
    """Per value: finite and within lo..hi (`lo`, `hi` broadcast against `values`, one per column, say)."""
    values = np.asarray(values, dtype=np.float64)
    return np.isfinite(values) & (values >= lo) & (values <= hi)


def number_error(name: str, text: str, lo: float = -MAX_TABLE_NUMBER, hi: float = MAX_TABLE_NUMBER,
                 unit: str = "") -> str:
    """Why a table's number is refused (after the file and line): "NAME 'TEXT' is not a finite number" or
    "NAME 'TEXT' is outside LO..HI UNIT"."""
    try:
        finite = math.isfinite(float(text))
    except ValueError:
        finite = False
    if not finite:
        return f"{name} {text!r} is not a finite number"
    return f"{name} {text!r} is outside {_bound(lo)}..{_bound(hi)}{' ' + unit if unit else ''}"


def _bound(x: float) -> str:
    """A range's end as written in a message: -90, 0, 1e9."""
    if x == int(x) and abs(x) < 1e6:
        return str(int(x))
    return f"{x:.0e}".replace("e+0", "e").replace("e+", "e")


def check_table_numbers(where: str, names: Sequence[str], texts: Sequence[str], values: Sequence[float]
                        ) -> None:
    """UnlocError "WHERE: NAME 'TEXT' is not a finite number" (or "... is outside ...") at the first of one
    table row's numbers (`values`, parsed from `texts`) that is not finite or beyond ±MAX_TABLE_NUMBER."""
    for name, text, value in zip(names, texts, values, strict=True):
        if not -MAX_TABLE_NUMBER <= value <= MAX_TABLE_NUMBER:  # False for NaN too
            raise FormatError(f"{where}: {number_error(name, text)}")


def zero_quaternion(where: str, quat_xyzw: Sequence[float]) -> UnlocError:
    """The error for a pose row whose quaternion has zero norm (its numbers are known to be finite)."""
    values = " ".join(f"{q:g}" for q in quat_xyzw)
    return UnlocError(f"{where}: quaternion qx qy qz qw = {values} has zero norm (no rotation)")


def warn(message: str, above: Progress | None = None) -> None:
    """One warning line on stderr (also with --quiet: it says that something is left out); `above`: the
    progress line being drawn, which the warning must not break."""
    text = f"unloc convert: warning: {message}"
    if above is not None:
        above.print_above(text)
    else:
        print(text, file=sys.stderr)


def window_text(options: ConvertOptions) -> str:
    """The --start/--duration window in words, for a message that nothing falls inside it."""
    end = "to the end" if options.duration_s is None else f"--duration {options.duration_s}"
    return f"--start {options.start_s} {end}"


def windowed(options: ConvertOptions) -> bool:
    """Whether --start or --duration cut the conversion (else every frame and row is converted)."""
    return options.start_s > 0 or options.duration_s is not None


def window_ns(options: ConvertOptions, t0: int) -> tuple[int, int | None]:
    """The [lo, hi) frame-time window of --start/--duration from the first frame time t0 (hi None: to the
    end)."""
    lo = t0 + round(options.start_s * 1e9)
    hi = None if options.duration_s is None else lo + round(options.duration_s * 1e9)
    return lo, hi


def in_window(t_ns: int, lo: int, hi: int | None) -> bool:
    """Whether a frame time lies in the [lo, hi) window of `window_ns` (hi None: to the end)."""
    return lo <= t_ns and (hi is None or t_ns < hi)


def require_sensor(options: ConvertOptions, sensor: str, dataset: str) -> None:
    """UnlocError when --sensors names something a single-sensor dataset does not have."""
    if options.sensors is None:
        return
    unknown = [s for s in options.sensors if s != sensor]
    if unknown:
        raise ConfigError(f"--sensors: {dataset} has only the sensor {sensor!r}, not {', '.join(unknown)}")


def reject(msg: str, skip_bad: bool, skipped: list[str]) -> None:
    """Raise UnlocError(msg); with --skip-bad record it in `skipped` instead (the caller skips the item)."""
    if not skip_bad:
        raise FormatError(msg)
    skipped.append(msg)


def lidar_frames_in_window(
    options: ConvertOptions,
    rows: list[tuple[int, Path, int]],
    table: Path,
    decoder: str,
    skipped: list[str],
) -> list[SourceFrame]:
    """The `lidar` frames of (time_ns, scan path, table line) rows inside --start/--duration.

    A row inside the window naming a missing scan is an error naming the table and line, or, with
    --skip-bad, a skipped entry; rows outside the window are not looked at.
    """
    from unloc_stream import topics
    if not rows:
        return []
    lo, hi = window_ns(options, rows[0][0])
    frames = []
    for t, scan, lineno in rows:
        if not in_window(t, lo, hi):
            continue
        if not os.path.lexists(scan):  # what is there but no regular file: check_frame_files names it
            msg = f"{table}: line {lineno}: names a missing file {scan}"
            reject(msg, options.skip_bad, skipped)
            continue
        frames.append(SourceFrame("lidar", topics.sensor_topic("lidar"), t, str(scan), decoder, "lidar"))
    return frames
