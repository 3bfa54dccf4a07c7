"""Any folder of PCD scans with a pose table (the Perth-WA case): poses in TUM, KITTI or CSV form.

Scans are read with pypcd4 after a header check of our own, so a bad header or a short data block is
reported with the file and the byte. Frames are paired with poses by order (the n-th scan by name, or by
number when every name is an integer, with the n-th row) or by time (scan file names are timestamps;
poses are interpolated at them).
"""

from __future__ import annotations

import argparse
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np

from unloc_stream import topics
from unloc_stream.datasets.base import (
    Dataset,
    Listing,
    SourceFrame,
    StaticTransform,
    check_number,
    in_window,
    reject,
    require_sensor,
    time_in_range,
    warn,
    window_ns,
    window_text,
)
from unloc_stream.datasets.decoding import DecodeResult, open_regular, point_cloud_result, read_bytes
from unloc_stream.datasets.pose_tables import (
    UNITS_NS,
    data_lines,
    read_csv_poses,
    read_kitti_poses,
    read_tum,
    row_ordinals,
    seconds_to_ns,
)
from unloc_stream.errors import ConfigError, FormatError, InputError, UnlocError
from unloc_stream.frames import NATIVE_VEHICLE, NativeFrames

T = TypeVar("T")

PCD_TYPES = {
    ("F", 4): "<f4",
    ("F", 8): "<f8",
    ("U", 1): "u1",
    ("U", 2): "<u2",
    ("U", 4): "<u4",
    ("U", 8): "<u8",
    ("I", 1): "i1",
    ("I", 2): "<i2",
    ("I", 4): "<i4",
    ("I", 8): "<i8",
}
PADDING = "_"
"""The PCD field name of padding bytes: any SIZE, TYPE and COUNT, never decoded."""
VERSIONS = ("0.7", ".7")
"""PCD header versions read (PCL writes either spelling)."""
HEADER_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
HEADER_READ = 4096
"""Bytes of a scan read when listing, to see its VIEWPOINT (a longer header is checked when decoded)."""


def parse_header(data: bytes, source: str) -> tuple[dict[str, list[str]], int]:
    """The PCD header fields and data offset; UnlocError on a bad header (all pypcd4 relies on is checked)."""
    fields: dict[str, list[str]] = {}
    at: dict[str, int] = {}
    pos = 0
    required = ("VERSION", "FIELDS", "SIZE", "TYPE", "WIDTH", "HEIGHT", "POINTS", "DATA")
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
            raise FormatError(f"{source}: byte {pos}: PCD header ends before its DATA line")
        try:
            line = data[pos:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise FormatError(f"{source}: byte {pos}: PCD header line is not ASCII") from None
        start, pos = pos, end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        if key not in HEADER_KEYS:
            raise FormatError(f"{source}: byte {start}: unknown PCD header line {line[:40]!r}")
        fields[key], at[key] = values, start
        if key == "DATA":
            break
    missing = [k for k in required if k not in fields]
    if missing:
        raise FormatError(f"{source}: PCD header lacks {', '.join(missing)}")
    if fields["VERSION"][:1] not in ([v] for v in VERSIONS):
        raise FormatError(f"{source}: byte {at['VERSION']}: PCD VERSION {' '.join(fields['VERSION'])} is not "
                         "supported (0.7 is)")
    names = fields["FIELDS"]
    n = len(names)
    if all(name == PADDING for name in names):
        raise FormatError(f"{source}: byte {at['FIELDS']}: PCD FIELDS names no field"
                         f"{f' but padding ({PADDING})' if n else ''}")
    seen: set[str] = set()
    for name in names:
        if name in seen and name != PADDING:
            raise FormatError(f"{source}: byte {at['FIELDS']}: PCD FIELDS names {name!r} twice")
        seen.add(name)
    fields.setdefault("COUNT", ["1"] * n)  # PCD v0.7: COUNT defaults to 1 per field
    for key in ("SIZE", "TYPE", "COUNT"):
        if len(fields[key]) != n:
            raise FormatError(f"{source}: PCD header {key} has {len(fields[key])} entries for {n} FIELDS")
    try:
        width, height, points = (int(fields[k][0]) for k in ("WIDTH", "HEIGHT", "POINTS"))
    except (ValueError, IndexError):
        raise FormatError(f"{source}: PCD header WIDTH/HEIGHT/POINTS are not integers") from None
    if min(width, height, points) < 0:
        raise FormatError(f"{source}: PCD header WIDTH/HEIGHT/POINTS are negative")
    if width * height != points:
        raise FormatError(f"{source}: PCD header POINTS {points} is not WIDTH × HEIGHT = {width * height}")
    if fields["DATA"][:1] not in (["ascii"], ["binary"], ["binary_compressed"]):
        raise FormatError(
            f"{source}: PCD header DATA {' '.join(fields['DATA'])!r} is not ascii, binary or "
            "binary_compressed"
        )
    for name, size, typ, count in zip(names, fields["SIZE"], fields["TYPE"], fields["COUNT"], strict=True):
        if (typ, int(size) if size.isdigit() else -1) not in PCD_TYPES:
            raise FormatError(
                f"{source}: PCD field {name!r} has TYPE {typ} SIZE {size}, which is not supported"
            )
        if not (count.isascii() and count.isdigit() and int(count) > 0):
            raise FormatError(f"{source}: byte {at.get('COUNT')}: PCD COUNT {count!r} of field {name!r} is "
                             "not a positive integer")
        if name != PADDING and count != "1":  # a COUNT > 1 field would need an array field in PointCloud
            raise FormatError(f"{source}: byte {at.get('COUNT')}: PCD field {name!r} has COUNT {count}; only "
                             f"padding ({PADDING}) may have COUNT > 1")
    if "VIEWPOINT" in fields:
        try:
            ok = len(fields["VIEWPOINT"]) == 7 and all(np.isfinite(float(v)) for v in fields["VIEWPOINT"])
        except ValueError:
            ok = False
        if not ok:
            raise FormatError(f"{source}: byte {at['VIEWPOINT']}: PCD VIEWPOINT needs 7 numbers (tx ty tz qw "
                             f"qx qy qz), got {' '.join(fields['VIEWPOINT'])!r}")
    return fields, pos


def moved_viewpoint(header: dict[str, list[str]]) -> str | None:
    """The header's VIEWPOINT text when it is not the identity (0 0 0 1 0 0 0, or qw = -1), else None."""
    values = [float(v) for v in header.get("VIEWPOINT", ["0", "0", "0", "1", "0", "0", "0"])]
    if values[:3] == [0, 0, 0] and values[4:] == [0, 0, 0] and abs(values[3]) == 1:
        return None
    return " ".join(header["VIEWPOINT"])


def check_data(data: bytes, header: dict[str, list[str]], offset: int, source: str) -> None:
    """UnlocError when the data block is shorter than the header says (trailing bytes are allowed), or
    when the header declares more points or bytes than the limits (limits.py) allow."""
    from unloc_stream.limits import check_points, record_limit_text

    points = int(header["POINTS"][0])
    step = sum(int(s) * int(c) for s, c in zip(header["SIZE"], header["COUNT"], strict=True))
    check_points(points, source)
    too_big = record_limit_text(points * step)
    if too_big:
        raise FormatError(f"{source}: PCD data of {points} points × {step} bytes: {too_big}")
    kind = header["DATA"][0]
    have = len(data) - offset
    if kind == "binary" and have < points * step:
        raise FormatError(
            f"{source}: byte {len(data)}: data block is {have} bytes, expected {points * step} "
            f"({points} points × {step})"
        )
    if kind == "binary_compressed":
        if have < 8:
            raise FormatError(f"{source}: byte {len(data)}: binary_compressed block has no size words")
        compressed, uncompressed = np.frombuffer(data, dtype="<u4", count=2, offset=offset)
        if have - 8 < int(compressed):
            raise FormatError(
                f"{source}: byte {len(data)}: compressed block is {have - 8} bytes, the header "
                f"says {int(compressed)}"
            )
        if int(uncompressed) != points * step:
            raise FormatError(
                f"{source}: byte {offset + 4}: uncompressed size {int(uncompressed)} is not "
                f"{points} points × {step}"
            )


def plain_header(header: dict[str, list[str]]) -> bytes:
    """The header as pypcd4 is given it: COUNT always present, the fields named f0, f1, ... in file order."""
    # pypcd4 requires COUNT, names padding at random and cuts names at characters its pattern lacks; with
    # plain names its columns come back in the file's order and are mapped to the real names by position.
    n = len(header["FIELDS"])
    lines = [
        f"VERSION {header['VERSION'][0]}",
        "FIELDS " + " ".join(f"f{k}" for k in range(n)),
        *(f"{key} {' '.join(header[key])}" for key in ("SIZE", "TYPE", "COUNT")),
        *(f"{key} {header[key][0]}" for key in ("WIDTH", "HEIGHT", "POINTS", "DATA")),
    ]
    return ("\n".join(lines) + "\n").encode("ascii")


class _PcdStream:
    """What pypcd4 reads: the lines of `plain_header`, then the file's data block, not copied (for speed)."""

    def __init__(self, header: bytes, data: bytes, offset: int) -> None:
        import io

        self._lines = header.splitlines(keepends=True)
        self._data = io.BytesIO(data)  # shares the bytes of `data` until written, which it never is
        self._data.seek(offset)

    def __iter__(self) -> _PcdStream:
        return self

    def __next__(self) -> bytes:
        return self._lines.pop(0) if self._lines else next(self._data)

    def read(self, size: int = -1) -> bytes:
        return self._data.read(size)

    def seek(self, pos: int, whence: int = 0) -> int:
        return self._data.seek(pos, whence)


def load_pcd(data: bytes, source: str) -> tuple[np.ndarray, dict[str, list[str]]]:
    """`read_pcd`'s points and the checked header (for its VIEWPOINT)."""
    from pypcd4 import PointCloud

    header, offset = parse_header(data, source)
    check_data(data, header, offset, source)
    names, counts = header["FIELDS"], [int(c) for c in header["COUNT"]]
    try:
        cloud = PointCloud.from_fileobj(_PcdStream(plain_header(header), data, offset))
    except Exception as exc:  # pypcd4 (numpy, lzf) raises several types on damaged data
        first = next((ln.strip() for ln in str(exc).splitlines() if ln.strip()), "")
        raise FormatError(f"{source}: PCD data does not decode: {type(exc).__name__}"
                         f"{': ' + first if first else ''}") from None
    points = np.atleast_1d(cloud.pc_data)  # loadtxt gives a 0-d array for one ascii point
    if points.shape[0] != int(header["POINTS"][0]):
        raise FormatError(f"{source}: decoded {points.shape[0]} points, the header says "
                          f"{header['POINTS'][0]}")
    # pypcd4 has a column per field, or per element of a COUNT > 1 field; padding is dropped by position.
    columns = points.dtype.names
    starts = np.cumsum([0, *counts[:-1]])
    kept = [columns[int(k)] for k, name in zip(starts, names, strict=True) if name != PADDING]
    want = np.dtype(
        [
            (n, PCD_TYPES[(t, int(s))])
            for n, s, t in zip(names, header["SIZE"], header["TYPE"], strict=True)
            if n != PADDING
        ]
    )
    if len(kept) == len(columns) and [points.dtype[c] for c in kept] == [want[k] for k in range(len(kept))]:
        points = points.view(want)  # the file's own packed layout: only the names change, no copy
    else:
        points = points[kept].astype(want)  # structured assignment goes by position
    return np.ascontiguousarray(points), header


def read_pcd(data: bytes, source: str) -> np.ndarray:
    """The points of a PCD file as a structured array of the file's own field names and types, no padding."""
    return load_pcd(data, source)[0]


def point_cloud_fields(points: np.ndarray, source: str) -> np.ndarray:
    """64-bit integer fields as float64 (a PointCloud has none); UnlocError at a value float64 cannot hold."""
    wide = [n for n in points.dtype.names if points.dtype[n].kind in "iu" and points.dtype[n].itemsize == 8]
    if not wide:
        return points
    for name in wide:
        column = points[name]
        with np.errstate(invalid="ignore", over="ignore"):
            lossy = np.flatnonzero(column.astype("<f8").astype(column.dtype) != column)
        if lossy.size:
            k = int(lossy[0])
            kind = "I" if column.dtype.kind == "i" else "U"
            raise FormatError(f"{source}: point {k}: PCD field {name!r} ({kind} 8) holds {int(column[k])}, "
                             "which float64 cannot hold exactly (a PointCloud has no 64-bit integers)")
    return points.astype([(n, "<f8" if n in wide else points.dtype[n]) for n in points.dtype.names])


VIEWPOINT_WARNING = "pcd-viewpoint"
"""The kind of the VIEWPOINT warning (`DecodeResult.warn_once`): one per conversion."""


def viewpoint_warning(source: str, viewpoint: str) -> str:
    """The warning that a scan's VIEWPOINT is not applied to its points."""
    return (f"{source}: VIEWPOINT {viewpoint} is not applied: the points are kept as stored (as PCL does; "
            "the viewpoint is only the acquisition origin)")


def decode_pcd(frame: SourceFrame) -> DecodeResult:
    """A PCD scan → PointCloud with every field of the file, points exactly as stored (NaNs kept)."""
    # The points stay in the frame they are stored in, as in PCL; a VIEWPOINT other than the identity is
    # handed to the writer, which warns once per conversion, unless the listing already did
    # (`viewpoint_warned` in the frame's params).
    data = read_bytes(frame.path)
    points, header = load_pcd(data, frame.path)
    out = point_cloud_result(frame, point_cloud_fields(points, frame.path), len(data))
    viewpoint = moved_viewpoint(header)
    if viewpoint is not None and not dict(frame.params).get("viewpoint_warned"):
        out.warn_once(VIEWPOINT_WARNING, viewpoint_warning(frame.path, viewpoint))
    return out


def warn_first_viewpoint(first: Path) -> bool:
    """Warn now, before the progress line, when the first scan has a VIEWPOINT; whether it did (then the
    decoders need not report one)."""
    # A header this cannot read (too long, damaged) is left to the decoder, which reports it or warns.
    try:
        with open_regular(first) as f:
            head = f.read(HEADER_READ)
        viewpoint = moved_viewpoint(parse_header(head, str(first))[0])
    except (OSError, UnlocError):
        return False
    if viewpoint is not None:
        warn(viewpoint_warning(str(first), viewpoint))
    return viewpoint is not None


def scan_order(paths: list[Path]) -> list[Path]:
    """Scans by name, or by number when every name is an integer (Apollo ids are not zero-padded)."""
    if paths and all(re.fullmatch("[0-9]+", p.stem) for p in paths):
        return sorted(paths, key=lambda p: (int(p.stem), p.name))
    return sorted(paths)


# --- pose tables ----------------------------------------------------------------------------------


_NUMBER = re.compile(r"^\d+(\.\d+)?$")


@dataclass(frozen=True)
class PcdSettings:
    """The PCD folder's own conversion settings: the pose table, its form and how scans pair with it."""

    poses: Path | None = None
    """The pose table (needed)."""
    pose_format: str = "tum"
    """tum, kitti or csv."""
    csv_columns: str = "timestamp,x,y,z,qx,qy,qz,qw"
    time_unit: str = "s"
    match: str = "order"
    """order: scans and rows one to one; time: each scan's time from its file name."""
    rate: float = 10.0
    """Frames per second with KITTI poses (which carry no times)."""

    def __post_init__(self) -> None:
        for name, allowed in (("pose_format", ("tum", "kitti", "csv")), ("time_unit", tuple(UNITS_NS)),
                              ("match", ("order", "time"))):
            if getattr(self, name) not in allowed:
                flag = "--" + name.replace("_", "-")
                raise ConfigError(f"{flag} {getattr(self, name)}: use {', '.join(allowed)}")
        check_number("--rate", self.rate, "a finite number > 0 (frames per second)", self.rate > 0)


class PcdFolderDataset(Dataset):
    """A folder of `.pcd` scans plus a pose table."""

    name = "pcd"
    settings_type = PcdSettings
    layout = "a folder of *.pcd scans (any PCD v0.7 encoding) and a pose table given with --poses"

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """Pose-table options of the generic PCD folder (also used by kitti for --poses)."""
        d = PcdSettings
        group = parser.add_argument_group("pcd (and kitti --poses)")
        group.add_argument("--poses", type=Path, metavar="FILE", default=argparse.SUPPRESS,
                           help="pose table: pcd needs it; kitti defaults to ../../poses/<seq>.txt")
        group.add_argument("--pose-format", choices=("tum", "kitti", "csv"), default=argparse.SUPPRESS,
                           help="pcd: pose rows as TUM 't x y z qx qy qz qw', KITTI 12 values, or CSV "
                                f"(default: {d.pose_format})")
        group.add_argument("--csv-columns", metavar="T,X,Y,Z,QX,QY,QZ,QW", default=argparse.SUPPRESS,
                           help="pcd --pose-format csv: the header names of time, position and quaternion "
                                f"(default: {d.csv_columns})")
        group.add_argument("--time-unit", choices=tuple(UNITS_NS), default=argparse.SUPPRESS,
                           help=f"pcd: unit of csv times and of scan file names with --match time "
                                f"(default: {d.time_unit})")
        group.add_argument("--match", choices=("order", "time"), default=argparse.SUPPRESS,
                           help="pcd: pair scans (sorted by name, or by number when every name is an "
                                "integer) with pose rows one to one, or read each scan's time from its "
                                f"file name and interpolate the poses there (default: {d.match})")
        group.add_argument("--rate", type=float, metavar="HZ", default=argparse.SUPPRESS,
                           help=f"pcd --pose-format kitti: frame rate that gives the frame times "
                                f"(default: {d.rate:g})")

    def list(self) -> Listing:
        """Pair the scans with the pose table."""
        from unloc_stream.datasets.groundtruth import Trajectory

        require_sensor(self.options, "lidar", self.name)
        root, own = self.root, self.settings
        if not root.is_dir():
            raise InputError(f"{root}: not a folder (expected {self.layout})")
        scans = scan_order([p for p in root.iterdir() if p.suffix == ".pcd"])
        if not scans:
            raise FormatError(f"{root}: no .pcd files (expected {self.layout})")
        poses_path = own.poses
        if poses_path is None:
            raise ConfigError(f"{root}: the pcd layout needs --poses FILE (and --pose-format tum|kitti|csv)")
        poses_path = Path(poses_path)
        fmt, unit = own.pose_format, own.time_unit
        skip_bad, skipped = self.options.skip_bad, []
        rate = float(own.rate)
        if fmt == "kitti":
            mats, lines = read_kitti_poses(poses_path, skip_bad, skipped)
            period = 1e9 / rate
            times = [round(k * period) for k in row_ordinals(poses_path, lines)]
        elif fmt == "csv":
            columns = str(own.csv_columns).split(",")
            times, mats, lines = read_csv_poses(poses_path, columns, unit, skip_bad, skipped)
        else:
            times, mats, lines = read_tum(poses_path, skip_bad, skipped)
        if len(mats) < 2:
            raise FormatError(f"{poses_path}: needs at least 2 poses, has {len(mats)}")
        outside = next((k for k, t in enumerate(times) if not time_in_range(t)), None)
        if outside is not None:
            given = f" (from --rate {rate})" if fmt == "kitti" else ""
            raise FormatError(f"{poses_path}: line {lines[outside]}: time {times[outside]} ns{given} is "
                             "outside the times a conversion can write (0..2^63-1 ns)")
        if own.match == "time":
            if fmt == "kitti":
                raise ConfigError(f"{poses_path}: KITTI poses carry no times; use --match order")
            frame_times = []
            for p in scans:
                if not _NUMBER.match(p.stem):
                    raise ConfigError(f"{p}: --match time needs scan names that are times, got {p.stem!r}")
                frame_times.append(seconds_to_ns(p.stem, unit))
            order = np.argsort(frame_times, kind="stable")
            scans = [scans[i] for i in order]
            frame_times = [frame_times[i] for i in order]
            # Two names of one time (`321.2.pcd`, `321.20.pcd`) would give two frames at one time.
            keep = [0] if scans else []
            for k in range(1, len(scans)):
                if frame_times[k] == frame_times[keep[-1]]:
                    reject(f"{scans[k]}: --match time: its name gives the time of {scans[keep[-1]].name} "
                           f"({frame_times[k]} ns); one scan per time", skip_bad, skipped)
                    continue
                keep.append(k)
            scans, frame_times = [scans[k] for k in keep], [frame_times[k] for k in keep]
            if frame_times and not time_in_range(frame_times[-1]):  # sorted: the last is the latest
                late = next(k for k, t in enumerate(frame_times) if not time_in_range(t))
                raise ConfigError(f"{scans[late]}: --match time: its name gives {frame_times[late]} ns, "
                                  "later than the times a conversion can write (0..2^63-1 ns; check "
                                  "--time-unit)")
        else:
            header = 1 if fmt == "csv" else 0
            rows = len(data_lines(poses_path)) - header
            if len(scans) != rows:
                raise ConfigError(
                    f"{root}: {len(scans)} scans but {poses_path} has {rows} poses "
                    "(--match order pairs them one to one)"
                )
            # A row left out by --skip-bad takes its scan with it.
            scans = [scans[k] for k in row_ordinals(poses_path, lines, header)]
            frame_times = list(times)
        trajectory = Trajectory.from_matrices(np.array(times, dtype=np.int64), mats, "poses")
        lo, hi = window_ns(self.options, frame_times[0])
        kept = [(p, t) for p, t in zip(scans, frame_times, strict=True) if in_window(t, lo, hi)]
        if not kept:
            raise FormatError(f"{root}: no scans inside {window_text(self.options)}")
        params = (("viewpoint_warned", True),) if warn_first_viewpoint(kept[0][0]) else ()
        frames = [
            SourceFrame("lidar", topics.sensor_topic("lidar"), t, str(p), f"{__name__}:decode_pcd", "lidar",
                        params)
            for p, t in kept
        ]
        listing = Listing(frames=frames, skipped=skipped, trajectory=trajectory)
        listing.transforms = [
            StaticTransform(NATIVE_VEHICLE, "lidar", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        ]
        listing.metadata["dataset"] = {
            "name": "pcd",
            "source": self.source.name,
            "poses": poses_path.name,
            "pose_format": fmt,
            "vehicle_frame": "the LiDAR frame (poses are T_world_lidar)",
        }
        listing.native = NativeFrames("enu", "flu", f"{poses_path.name}'s world")
        return listing


DATASET = PcdFolderDataset
