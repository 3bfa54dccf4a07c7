"""Oxford Radar RobotCar and the original Oxford RobotCar: a sequence folder with every sensor.

Sensors are found by their folder names and `<sensor>.timestamps` files as the SDK finds them;
`gps/ins.csv` gives the ground truth (INS frame → vehicle = stereo frame through the INS extrinsics),
`gt/radar_odometry.csv` or `vo/vo.csv` stand in where there is no INS.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from unloc_stream import topics
from unloc_stream.datasets import navtech, velodyne
from unloc_stream.datasets.base import (
    MAX_TABLE_NUMBER,
    MAX_TIME_NS,
    TIMES_TEXT,
    Attachment,
    Dataset,
    Listing,
    Message,
    SourceFrame,
    StaticTransform,
    in_window,
    number_error,
    numbers_in_range,
    present,
    reject,
    source_path,
    time_in_range,
    times_in_range,
    warn,
    window_ns,
    window_text,
    windowed,
)
from unloc_stream.datasets.decoding import DecodeResult, open_regular, point_cloud_result, read_bytes
from unloc_stream.datasets.png_gray import decode_png_gray
from unloc_stream.errors import ConfigError, FormatError, InputError
from unloc_stream.frames import NATIVE_VEHICLE, NATIVE_WORLD, CameraModel, NativeFrames
from unloc_stream.mcap import foxglove_msgs as fm

if TYPE_CHECKING:
    from unloc_stream.datasets.groundtruth import Trajectory

INS_HEADER = (
    "timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,"
    "velocity_north,velocity_east,velocity_down,roll,pitch,yaw"
)
GPS_HEADER = (
    "timestamp,num_satellites,latitude,longitude,altitude,latitude_sigma,longitude_sigma,altitude_sigma,"
    "northing,easting,down,utm_zone"
)
VO_HEADER = "source_timestamp,destination_timestamp,x,y,z,roll,pitch,yaw"
RADAR_ODOMETRY_HEADER = VO_HEADER + ",source_radar_timestamp,destination_radar_timestamp"

# sensor name -> (folder under the sequence, timestamps file stem, decoder)
CAMERAS: dict[str, tuple[str, str, str]] = {
    "stereo_left": ("stereo/left", "stereo", "bayer_gbrg8"),
    "stereo_centre": ("stereo/centre", "stereo", "bayer_gbrg8"),
    "stereo_right": ("stereo/right", "stereo", "bayer_gbrg8"),
    "mono_left": ("mono_left", "mono_left", "bayer_rggb8"),
    "mono_right": ("mono_right", "mono_right", "bayer_rggb8"),
    "mono_rear": ("mono_rear", "mono_rear", "bayer_rggb8"),
}
LIDARS = ("velodyne_left", "velodyne_right")
SICK = ("lms_front", "lms_rear", "ldmrs")
SENSOR_SUFFIXES = {**dict.fromkeys(LIDARS, (".png", ".bin")), **dict.fromkeys(SICK, (".bin",))}
"""The frame files of a sensor's folder, by suffix (.png where not named)."""
SENSORS = ("radar", *LIDARS, *CAMERAS, *SICK)
POSE_CHANNELS = ("ins", "gps", "vo", "radar_odometry")
# ground-truth source (Trajectory.source) -> the `world` frame its poses are in (metadata `world_frame`)
WORLD_FRAMES = {
    "ins": "UTM: x northing, y easting, z down",
    "radar_odometry": "the vehicle frame at the first radar odometry pose (x forward, y right, z down)",
    "vo": "the vehicle frame at the first VO pose (x forward, y right, z down)",
}
NO_WORLD_FRAME = "none: no ground truth (no gps/ins.csv, gt/radar_odometry.csv or vo/vo.csv)"
# extrinsics file -> the sensor frames it places (stereo.txt places all three stereo cameras)
EXTRINSIC_FRAMES = {
    "radar": ("radar",),
    "velodyne_left": ("velodyne_left",),
    "velodyne_right": ("velodyne_right",),
    "ins": ("ins",),
    "lms_front": ("lms_front",),
    "lms_rear": ("lms_rear",),
    "ldmrs": ("ldmrs",),
    "mono_left": ("mono_left",),
    "mono_right": ("mono_right",),
    "mono_rear": ("mono_rear",),
    "stereo": ("stereo_left", "stereo_centre", "stereo_right"),
}
CAMERA_MODELS = {
    "stereo_centre": "stereo_narrow_left",
    "stereo_left": "stereo_wide_left",
    "stereo_right": "stereo_wide_right",
    "mono_left": "mono_left",
    "mono_right": "mono_right",
    "mono_rear": "mono_rear",
}


def published_extrinsics() -> dict[str, tuple[float, ...]]:
    """The SDK's published extrinsics shipped with unloc (x, y, z, roll, pitch, yaw)."""
    text = resources.files("unloc_stream").joinpath("data/oxford_extrinsics.json").read_text()
    return {k: tuple(float(x) for x in v) for k, v in json.loads(text).items() if not k.startswith("_")}


def read_extrinsics_dir(directory: Path) -> dict[str, tuple[float, ...]]:
    """Read the SDK's `extrinsics/*.txt` (one line `x y z roll pitch yaw` each)."""
    if not directory.is_dir():
        raise FormatError(f"{directory}: extrinsics folder not found")
    out: dict[str, tuple[float, ...]] = {}
    for path in sorted(directory.glob("*.txt")):
        fields = _read_text(path).split()
        try:
            values = tuple(float(v) for v in fields)
        except ValueError:
            raise FormatError(f"{path}: line 1: expected 6 numbers x y z roll pitch yaw") from None
        if len(values) != 6:
            raise FormatError(f"{path}: line 1: expected 6 numbers x y z roll pitch yaw, got {len(values)}")
        out[path.stem] = values
    if not out:
        raise FormatError(f"{directory}: no extrinsics/*.txt files")
    return out


def sensor_pose_in_vehicle(name: str, xyzrpy: tuple[float, ...]) -> np.ndarray:
    """G_vehicle_sensor; the mono files are camera-from-vehicle, so they are inverted."""
    from unloc_core import geometry

    g = geometry.se3_from_xyzrpy(np.asarray(xyzrpy, dtype=np.float64))
    return geometry.invert_se3(g) if name.startswith("mono_") else g


def read_timestamps(
    path: Path, skip_bad: bool, skipped: list[str], seen: set[int] | None = None
) -> list[int]:
    """Frame times (µs) of a `.timestamps` file; strictly increasing, `<µs> <chunk>` per line. `seen`
    receives every time read, also those of rejected lines (their files are accounted for)."""
    out: list[int] = []
    for lineno, line in enumerate(_read_text(path).splitlines(), start=1):
        if not line.strip():
            continue
        fields = line.split()
        try:
            ts = int(fields[0])
            if len(fields) > 1:
                int(fields[1])
        except ValueError:
            msg = f"{path}: line {lineno}: expected '<timestamp_us> <chunk>', got {line.strip()!r}"
            reject(msg, skip_bad, skipped)
            continue
        if seen is not None:
            seen.add(ts)
        if not time_in_range(ts * 1000):
            reject(f"{path}: line {lineno}: timestamp {ts} µs is outside the times a conversion can write "
                   "(0..2^63-1 ns)", skip_bad, skipped)
            continue
        if out and ts <= out[-1]:
            msg = f"{path}: line {lineno}: timestamp {ts} goes backwards (previous line has {out[-1]})"
            reject(msg, skip_bad, skipped)
            continue
        out.append(ts)
    return out


def _read_text(path: Path) -> str:
    """A text file's contents; UnlocError naming the byte where it stops being text."""
    data = read_bytes(path)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise FormatError(f"{path}: line {line}, byte {exc.start}: not text") from None


# Number columns of the pose tables whose range is not ±MAX_TABLE_NUMBER: (lowest, highest, unit).
COLUMN_RANGES = {
    "latitude": (-90.0, 90.0, "degrees"),
    "longitude": (-180.0, 180.0, "degrees"),
    "latitude_sigma": (0.0, MAX_TABLE_NUMBER, "m"),
    "longitude_sigma": (0.0, MAX_TABLE_NUMBER, "m"),
    "altitude_sigma": (0.0, MAX_TABLE_NUMBER, "m"),
}


@dataclass
class PoseTable:
    """The rows of an Oxford CSV pose table that passed every check, as arrays."""

    lines: np.ndarray
    """The line number of each row."""
    times: np.ndarray
    """(N, k) int64 µs: the time columns asked for, the first strictly increasing."""
    numbers: np.ndarray
    """(N, m) float64: the number columns asked for, each finite and within its range."""
    texts: list[tuple[str, ...]]
    """The text columns asked for, per row."""


def read_pose_table(
    path: Path, header: str, times: tuple[str, ...], numbers: tuple[str, ...], skip_bad: bool,
    skipped: list[str], texts: tuple[str, ...] = (), what: str = "timestamp",
) -> PoseTable:
    """Read the named columns of an Oxford CSV pose table (header exactly `header`): `times` as integer µs,
    each within the times a conversion can write, the first strictly increasing; `numbers` as floats,
    finite and within ±MAX_TABLE_NUMBER (or their COLUMN_RANGES).

    A bad row is an error naming the file and its line (the first bad line of the file), or with
    `skip_bad` left out and named in `skipped`, in line order. Only the parsing is per row; the checks
    are on the arrays, so they cost next to nothing.
    """
    lines = _read_text(path).splitlines()
    first = lines[0].strip() if lines else ""
    if first != header:
        raise FormatError(f"{path}: line 1: header {first!r} is not the expected {header!r}")
    names = header.split(",")
    t_at, n_at, x_at = ([names.index(c) for c in cols] for cols in (times, numbers, texts))
    problems: list[tuple[int, str]] = []
    # Flat lists, no list kept per row: with 10^5 rows, the garbage collector's passes over such lists
    # took as long as the parsing.
    kept: list[int] = []
    t_flat: list[int] = []
    n_flat: list[float] = []
    x_flat: list[str] = []
    for lineno, line in enumerate(lines[1:], start=2):
        line = line.strip()
        if not line:
            continue
        f = line.split(",")
        if len(f) != len(names):
            problems.append((lineno, f"{path}: line {lineno}: {len(f)} columns, expected {len(names)}"))
            continue
        try:
            t = [int(f[k]) for k in t_at]
            v = [float(f[k]) for k in n_at]
        except ValueError as exc:
            problems.append((lineno, f"{path}: line {lineno}: malformed row ({exc})"))
            continue
        kept.append(lineno)
        t_flat += t
        n_flat += v
        x_flat += [f[k] for k in x_at]
    n = len(kept)
    try:
        t_arr = np.array(t_flat, dtype=np.int64).reshape(n, len(t_at))
    except OverflowError:  # a time beyond int64: clamped here (its own value is in t_flat for the message)
        t_arr = np.array([min(max(t, -1), MAX_TIME_NS) for t in t_flat], dtype=np.int64).reshape(n, len(t_at))
    v_arr = np.array(n_flat, dtype=np.float64).reshape(n, len(n_at))
    ranges = [COLUMN_RANGES.get(c, (-MAX_TABLE_NUMBER, MAX_TABLE_NUMBER, "")) for c in numbers]
    t_ok = times_in_range(t_arr, 1000)
    n_ok = numbers_in_range(v_arr, np.array([r[0] for r in ranges]), np.array([r[1] for r in ranges]))
    valid = t_ok.all(axis=1) & n_ok.all(axis=1)
    for r in np.flatnonzero(~valid).tolist():  # the bad rows only
        lineno = kept[r]
        if not t_ok[r].all():
            c = int(np.argmin(t_ok[r]))
            msg = f"{times[c]} {t_flat[r * len(t_at) + c]} µs is outside {TIMES_TEXT}"
        else:
            c = int(np.argmin(n_ok[r]))
            msg = number_error(numbers[c], lines[lineno - 1].strip().split(",")[n_at[c]], *ranges[c])
        problems.append((lineno, f"{path}: line {lineno}: {msg}"))
    # Strictly increasing, as a row loop that leaves out each row not after the last one kept: the last one
    # kept is the latest of all the valid rows before (one left out is not after it).
    good = np.flatnonzero(valid)
    first = t_arr[good, 0]
    latest = np.maximum.accumulate(first)
    before = np.concatenate((np.array([-1], dtype=np.int64), latest[:-1]))
    back = first <= before
    for j in np.flatnonzero(back).tolist():
        lineno = kept[int(good[j])]
        problems.append((lineno, f"{path}: line {lineno}: {what} {first[j]} goes backwards (previous row "
                                 f"has {before[j]})"))
    for _, msg in sorted(problems):
        reject(msg, skip_bad, skipped)  # without --skip-bad: raises at the first bad line
    good = good[~back]
    x_arr = np.array(x_flat, dtype=object).reshape(n, len(x_at))[good]
    return PoseTable(np.array(kept, dtype=np.int64)[good], t_arr[good], v_arr[good],
                     [tuple(r) for r in x_arr.tolist()])


@dataclass
class InsTable:
    """The rows of `gps/ins.csv` as arrays."""

    t_us: np.ndarray
    lla: np.ndarray
    ned: np.ndarray
    rpy: np.ndarray
    status: list[str]


def read_ins(path: Path, skip_bad: bool, skipped: list[str]) -> InsTable:
    """Parse `gps/ins.csv`: exact header, 15 columns, times strictly increasing, numbers in range."""
    table = read_pose_table(
        path, INS_HEADER, ("timestamp",),
        ("latitude", "longitude", "altitude", "northing", "easting", "down", "roll", "pitch", "yaw"),
        skip_bad, skipped, texts=("ins_status",),
    )
    if len(table.lines) < 2:
        raise FormatError(f"{path}: needs at least 2 rows to interpolate, has {len(table.lines)}")
    v = table.numbers
    return InsTable(table.times[:, 0].copy(), v[:, 0:3].copy(), v[:, 3:6].copy(), v[:, 6:9].copy(),
                    [x[0] for x in table.texts])


def read_relative(
    path: Path, header: str, skip_bad: bool, skipped: list[str]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Parse `vo.csv` / `radar_odometry.csv`: source µs, destination µs, xyzrpy (N, 6), extra columns (the
    radar file times, µs)."""
    names = header.split(",")
    table = read_pose_table(
        path, header, (names[0], names[1], *names[8:]), tuple(names[2:8]), skip_bad, skipped,
        what="source timestamp",
    )
    if not len(table.lines):
        raise FormatError(f"{path}: no rows")
    t = table.times
    return t[:, 0].copy(), t[:, 1].copy(), table.numbers, t[:, 2:].copy()


@dataclass
class SensorListing:
    """What the listing of one sensor found: its folder, `.timestamps` file, frame times and file names."""

    folder: Path
    ts_file: Path | None
    stamps: list[int]
    names: set[str]


def rows_around(t_ns: np.ndarray, lo: int, hi: int | None, cut: bool) -> np.ndarray:
    """Which rows of a pose table (times strictly increasing) to write: every row without a --start/
    --duration cut; with one, the rows inside [lo, hi) and one row on each side, so that every frame in
    the window lies between two written poses."""
    t = np.asarray(t_ns, dtype=np.int64)
    if not cut:
        return np.ones(len(t), dtype=bool)
    keep = t >= lo
    if hi is not None:
        keep &= t < hi
    before = int(np.searchsorted(t, lo, side="left")) - 1  # the last row before the window
    if before >= 0:
        keep[before] = True
    if hi is not None:
        after = int(np.searchsorted(t, hi, side="left"))  # the first row at or after its end
        if after < len(t):
            keep[after] = True
    return keep


def _resolve_sensors(names: tuple[str, ...] | None) -> set[str] | None:
    if names is None:
        return None
    from unloc_stream.rig import default_sensors

    short = {alias.upper(): name for alias, name in default_sensors().aliases}
    out: set[str] = set()
    for raw in names:
        name = short.get(raw.upper(), raw)
        if name == "stereo":
            out.update(("stereo_left", "stereo_centre", "stereo_right"))
        elif name in SENSORS or name in POSE_CHANNELS:
            out.add(name)
        else:
            raise ConfigError(
                f"--sensors: unknown Oxford sensor {raw!r} "
                f"(known: {', '.join((*SENSORS, 'stereo', *POSE_CHANNELS))}, L1 L2 C1 C2 C3 R)"
            )
    return out


@dataclass(frozen=True)
class OxfordSettings:
    """Oxford's own conversion settings: extrinsics, camera models, the Velodyne source, the radar preview."""

    extrinsics: Path | None = None
    """The SDK's extrinsics/ folder (None: the published values shipped)."""
    models: Path | None = None
    """The SDK's models/ folder: camera models stored as attachments and metadata."""
    velodyne: str = "auto"
    """auto, png or bin."""
    radar_cartesian: bool = False
    cart_resolution: float = navtech.CART_RESOLUTION_M
    cart_width: int = navtech.CART_WIDTH_PX

    def __post_init__(self) -> None:
        if self.velodyne not in ("auto", "png", "bin"):
            raise ConfigError(f"--velodyne {self.velodyne}: use auto, png or bin")
        if self.cart_width < 2:
            raise ConfigError(f"--cart-width {self.cart_width}: must be at least 2 pixels")
        if not (self.cart_resolution > 0 and math.isfinite(self.cart_resolution)):
            raise ConfigError(f"--cart-resolution {self.cart_resolution}: must be > 0 m per pixel")


class OxfordDataset(Dataset):
    """An Oxford (Radar) RobotCar sequence folder."""

    name = "oxford"
    settings_type = OxfordSettings
    layout = (
        "an Oxford RobotCar sequence folder: radar/, velodyne_left/, velodyne_right/, stereo/left|centre|"
        "right/, mono_left|right|rear/, lms_front/, lms_rear/, ldmrs/ with <sensor>.timestamps, gps/ins.csv"
    )

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """Oxford options: extrinsics, camera models, the Velodyne source and the radar preview."""
        d = OxfordSettings
        group = parser.add_argument_group("oxford")
        group.add_argument("--extrinsics", type=Path, metavar="DIR", default=argparse.SUPPRESS,
                           help="read the SDK's extrinsics/*.txt instead of the published values shipped")
        group.add_argument("--models", type=Path, metavar="DIR", default=argparse.SUPPRESS,
                           help="the SDK's models/ folder: camera models stored as attachments and metadata")
        group.add_argument("--velodyne", choices=("auto", "png", "bin"), default=argparse.SUPPRESS,
                           help="Velodyne source: raw png (has ring and per-point time), planar bin, or png "
                                f"where present (default: {d.velodyne})")
        group.add_argument("--radar-cartesian", action="store_true", default=argparse.SUPPRESS,
                           help="also write a Cartesian preview of each radar scan on /radar/cartesian")
        group.add_argument("--cart-resolution", type=float, metavar="M", default=argparse.SUPPRESS,
                           help=f"metres per pixel of the Cartesian preview (default: {d.cart_resolution})")
        group.add_argument("--cart-width", type=int, metavar="PX", default=argparse.SUPPRESS,
                           help=f"width and height of the Cartesian preview (default: {d.cart_width})")

    def list(self) -> Listing:
        """Find every sensor's frames, read the pose tables and calibration."""
        # Imported here, not at the top, so that decoder processes do not load scipy.
        from unloc_core import geometry
        from unloc_stream.datasets.groundtruth import Trajectory, integrate_relative

        root = self.root
        opts = self.options
        own = self.settings
        if not root.is_dir():
            raise InputError(f"{root}: not a folder (expected {self.layout})")
        wanted = _resolve_sensors(opts.sensors)
        skipped: list[str] = []
        listed: dict[str, SensorListing] = {}
        for sensor in SENSORS:
            if wanted is not None and sensor not in wanted:
                continue
            found = self._sensor_listing(sensor, skipped)
            if found is not None and found.stamps:
                listed[sensor] = found
        ins_path, gps_path = root / "gps" / "ins.csv", root / "gps" / "gps.csv"
        vo_path, ro_path = root / "vo" / "vo.csv", root / "gt" / "radar_odometry.csv"
        if wanted is not None:
            absent = [s for s in SENSORS if s in wanted and s not in listed]
            if absent:
                held = [s for s in SENSORS if (root / CAMERAS.get(s, (s,))[0]).is_dir()]
                raise ConfigError(f"{root}: --sensors names {', '.join(absent)}, but the folder holds no "
                                 f"frames of {'it' if len(absent) == 1 else 'them'} (its sensor folders: "
                                 f"{', '.join(held) or 'none'})")
            if not listed:
                raise ConfigError(f"--sensors {','.join(opts.sensors or ())}: names no camera, LiDAR or "
                                 f"radar; a conversion needs at least one (with --sensors a pose channel is "
                                 f"written only when named beside one, as in --sensors radar,ins)")
        if not listed:
            found = [p.name for p in sorted(root.iterdir())] if any(root.iterdir()) else []
            what = f"it holds {', '.join(found[:8])}" if found else "it is empty"
            raise FormatError(f"{root}: no Oxford sensor data found ({what}); expected {self.layout}")

        # The window counts from the first listed frame; only the frames inside it are looked for.
        t0 = min(found.stamps[0] for found in listed.values()) * 1000
        lo, hi = window_ns(opts, t0)
        cut = windowed(opts)
        frames = []
        inside_window = 0
        for sensor, found in listed.items():
            sensor_frames, n_inside = self._sensor_frames(sensor, found, lo, hi, skipped)
            frames += sensor_frames
            inside_window += n_inside
        if not frames:
            if inside_window:  # every frame inside names a missing file, skipped with --skip-bad
                raise FormatError(f"{root}: every frame inside {window_text(opts)} names a missing file; "
                                 f"the first: {next(r for r in skipped if 'names a missing file' in r)}")
            t_end = max(found.stamps[-1] for found in listed.values()) * 1000
            raise FormatError(f"{root}: no frames inside {window_text(opts)} (the frames of the sensors "
                             f"converted span {(t_end - t0) / 1e9:.1f} s)")
        frames.sort(key=lambda f: (f.timestamp_ns, SENSORS.index(f.sensor)))

        def keep_rows(t_ns: np.ndarray) -> np.ndarray:
            return rows_around(t_ns, lo, hi, cut)

        if own.extrinsics is not None:
            ext = read_extrinsics_dir(own.extrinsics)
            ext_source = source_path(own.extrinsics).name  # a name: no bytes depend on the place
            self._warn_missing_extrinsics(own.extrinsics, ext, {f.sensor for f in frames})
        else:
            ext = published_extrinsics()
            ext_source = "published Oxford RobotCar SDK values (shipped with unloc)"
        g_vehicle_ins = sensor_pose_in_vehicle("ins", ext["ins"]) if "ins" in ext else None

        listing = Listing(frames=frames, skipped=skipped)
        listing.transforms = self._transforms(ext, {f.sensor for f in frames})
        listing.metadata["dataset"] = {
            "name": "oxford",
            "source": self.source.name,
            "extrinsics": ext_source,
            "world_frame": NO_WORLD_FRAME,  # set below from the ground truth used
            "vehicle_frame": "stereo camera: x forward, y right, z down",
        }

        def want(channel: str) -> bool:
            return wanted is None or channel in wanted

        ins = read_ins(ins_path, opts.skip_bad, skipped) if present(ins_path) else None
        if ins is not None:
            if g_vehicle_ins is None:
                raise FormatError(f"{own.extrinsics}: no ins.txt, needed to place the INS poses")
            try:
                traj = Trajectory(
                    ins.t_us * 1000,
                    ins.ned,
                    geometry.euler_to_quat(ins.rpy),
                    "ins",
                    geometry.invert_se3(g_vehicle_ins),
                )
            except ValueError as exc:
                raise FormatError(f"{ins_path}: {exc}") from None
            listing.trajectory = traj
            listing.metadata["dataset"]["utm_zone"] = self._utm_zone(ins_path)
            if want("ins"):
                self._ins_messages(listing, ins, traj, keep_rows)
        if present(gps_path) and want("gps"):
            self._gps_messages(listing, gps_path, keep_rows, skipped)
        for path, header, topic, source in (
            (ro_path, RADAR_ODOMETRY_HEADER, topics.RADAR_ODOMETRY, "radar_odometry"),
            (vo_path, VO_HEADER, topics.VO, "vo"),
        ):
            if not present(path):
                continue
            src, dst, xyzrpy, radar_times = read_relative(path, header, opts.skip_bad, skipped)
            rel = geometry.se3_from_xyzrpy(xyzrpy).reshape(-1, 4, 4)
            if want(source):
                self._odometry_messages(listing, topic, source, src, rel, ext, keep_rows(src * 1000))
            if listing.trajectory is None:
                if source == "radar_odometry":
                    # Radar odometry moves the radar frame: T_v = G_vr · T_r · inv(G_vr).
                    # Its rows are matched to scans by the radar file times (columns 8 and 9).
                    if "radar" not in ext:
                        raise FormatError(f"{own.extrinsics}: no radar.txt, needed to place {path}")
                    g_vr = sensor_pose_in_vehicle("radar", ext["radar"])
                    rel = g_vr @ rel @ geometry.invert_se3(g_vr)
                    src, dst = radar_times[:, 0], radar_times[:, 1]
                try:
                    listing.trajectory = integrate_relative(src * 1000, dst * 1000, rel, source)
                except ValueError as exc:
                    raise FormatError(f"{path}: {exc}") from None
        if listing.trajectory is not None:  # INS poses are UTM; integrated odometry starts at identity
            listing.metadata["dataset"]["world_frame"] = WORLD_FRAMES[listing.trajectory.source]
        if own.models is not None:
            self._camera_models(listing, own.models, {f.sensor for f in frames})
        cameras = self._camera_intrinsics(listing)
        if listing.trajectory is not None and listing.trajectory.source == "ins":
            listing.native = NativeFrames("ned", "frd", "UTM (northing, easting, down)",
                                          utm_zone=listing.metadata["dataset"].get("utm_zone", ""),
                                          cameras=cameras)
        else:
            listing.native = NativeFrames("frd", "frd", WORLD_FRAMES.get(
                listing.trajectory.source if listing.trajectory else "", "no ground truth"), local=True,
                cameras=cameras)
        listing.messages.sort(key=lambda m: (m.log_time_ns, m.topic))
        return listing

    # --- sensors ---------------------------------------------------------------------------------

    def _timestamps_file(self, folder: Path, stem: str, camera: bool) -> Path | None:
        """`<sensor>.timestamps` beside the folder; cameras also one level up (as the SDK looks)."""
        candidates = [folder.parent / f"{stem}.timestamps"]
        if camera and folder.parent != self.root:
            candidates.append(folder.parent.parent / f"{stem}.timestamps")
        for candidate in candidates:
            if present(candidate):
                return candidate
        return None

    def _sensor_listing(self, sensor: str, skipped: list[str]) -> SensorListing | None:
        """One sensor's frame times (one per `.timestamps` line, or per file when there is none) and the
        names in its folder; None without a folder. What is left out is warned of on stderr."""
        sub, stem, _ = CAMERAS.get(sensor, (sensor, sensor, ""))
        folder = self.root / sub
        ts_file = self._timestamps_file(folder, stem, sensor in CAMERAS)
        if not folder.is_dir():
            if ts_file is not None:
                n = sum(1 for line in _read_text(ts_file).splitlines() if line.strip())
                warn(f"{ts_file}: lists {n} frame{'s' if n != 1 else ''} but {folder}/ is missing "
                     f"({sensor} left out)")
            return None
        names = set(os.listdir(folder))  # one listing, no stat per frame: frames are looked up here
        stems = {n.partition(".")[0] for n in names if n.endswith(SENSOR_SUFFIXES.get(sensor, (".png",)))}
        stems = {int(x) for x in stems if x.isascii() and x.isdigit()}
        if ts_file is None:
            return SensorListing(folder, None, sorted(stems), names)
        seen: set[int] = set()
        stamps = read_timestamps(ts_file, self.options.skip_bad, skipped, seen)
        unlisted = len(stems - seen)
        if unlisted:
            warn(f"{folder}/: {unlisted} file{'s' if unlisted != 1 else ''} "
                 f"{'have' if unlisted != 1 else 'has'} no line in {ts_file.name} (left out)")
        return SensorListing(folder, ts_file, stamps, names)

    def _sensor_frames(
        self, sensor: str, found: SensorListing, lo: int, hi: int | None, skipped: list[str]
    ) -> tuple[list[SourceFrame], int]:
        """The frames of one sensor inside [lo, hi), and how many of its listed frames fall there; a frame
        there whose file is missing is an error (or, with --skip-bad, skipped)."""
        folder, ts_file, names = found.folder, found.ts_file, found.names
        suffix, decoder, params = ".png", "bayer", ()
        if sensor == "radar":
            decoder = "radar"
            params = (
                ("cartesian", self.settings.radar_cartesian),
                ("cart_resolution", float(self.settings.cart_resolution)),
                ("cart_width", int(self.settings.cart_width)),
            )
        elif sensor in LIDARS:
            # One source per sensor, so that its clouds all have one set of fields: with auto the raw
            # PNG when every listed frame has one, else the .bin when every one has that, else the PNG.
            mode = self.settings.velodyne
            if mode == "auto":
                has = {ext: all(f"{ts}{ext}" in names for ts in found.stamps) for ext in (".png", ".bin")}
                mode = "bin" if has[".bin"] and not has[".png"] else "png"
            suffix, decoder = f".{mode}", f"velodyne_{mode}"
        elif sensor in CAMERAS:
            params = (("encoding", CAMERAS[sensor][2]),)
        else:
            suffix, decoder, params = ".bin", "sick", (("ldmrs", sensor == "ldmrs"),)
        out: list[SourceFrame] = []
        n_inside = 0
        for ts in found.stamps:
            t = ts * 1000
            if not in_window(t, lo, hi):
                continue
            n_inside += 1
            path = folder / f"{ts}{suffix}"
            if path.name not in names:
                where = f"{ts_file}: timestamp {ts}" if ts_file else str(folder)
                reject(f"{where}: names a missing file {path}", self.options.skip_bad, skipped)
                continue
            out.append(
                SourceFrame(
                    sensor=sensor,
                    topic=topics.sensor_topic(sensor),
                    timestamp_ns=t,
                    path=str(path),
                    decoder=f"{__name__}:decode_{decoder}",
                    frame_id=sensor,
                    params=params,
                )
            )
        return out, n_inside

    # --- calibration -----------------------------------------------------------------------------

    def _transforms(self, ext: dict[str, tuple[float, ...]], sensors: set[str]) -> list[StaticTransform]:
        from unloc_core import geometry

        out = []
        for name, values in sorted(ext.items()):
            for child in EXTRINSIC_FRAMES.get(name, (name,)):
                if child != "ins" and child not in sensors:
                    continue
                p, q = geometry.matrix_to_pose(sensor_pose_in_vehicle(name, values))
                out.append(
                    StaticTransform(
                        NATIVE_VEHICLE, child, tuple(float(v) for v in p), tuple(float(v) for v in q)
                    )
                )
        return out

    @staticmethod
    def _warn_missing_extrinsics(
        directory: Path, ext: dict[str, tuple[float, ...]], sensors: set[str]
    ) -> None:
        """Warn of the converted sensors that --extrinsics DIR has no file for (they get no /tf_static)."""
        missing: dict[str, list[str]] = {}
        for sensor in sorted(sensors, key=SENSORS.index):
            name = next((k for k, frames in EXTRINSIC_FRAMES.items() if sensor in frames), sensor)
            if name not in ext:
                missing.setdefault(f"{name}.txt", []).append(sensor)
        if missing:
            left = [s for group in missing.values() for s in group]
            warn(f"{directory}: no {', '.join(missing)}, so {', '.join(left)} "
                 f"{'get' if len(left) > 1 else 'gets'} no transform on /tf_static")

    def _camera_models(self, listing: Listing, models: Path, sensors: set[str]) -> None:
        if not models.is_dir():
            raise FormatError(f"{models}: camera models folder not found")
        absent = []
        for sensor in sorted(sensors & set(CAMERA_MODELS), key=SENSORS.index):
            model = CAMERA_MODELS[sensor]
            txt = models / f"{model}.txt"
            if not present(txt):
                absent.append(f"{txt.name} ({sensor})")
                continue
            text = _read_text(txt)
            lines = [(n, ln.split()) for n, ln in enumerate(text.splitlines(), start=1) if ln.strip()]
            if len(lines) < 5:
                raise FormatError(f"{txt}: line {len(text.splitlines()) + 1}: ends after {len(lines)} "
                                 "line(s); expected 'fx fy cx cy' and 4 lines of G_camera_image")
            for k, (lineno, values) in enumerate(lines[:5]):
                what = "'fx fy cx cy'" if k == 0 else f"row {k} of G_camera_image"
                try:
                    ok = len(values) == 4 and all(math.isfinite(float(v)) for v in values)
                except ValueError:
                    ok = False
                if not ok:
                    got = " ".join(values)
                    raise FormatError(f"{txt}: line {lineno}: expected 4 numbers, {what}, got {got!r}")
            rows = [values for _, values in lines]
            fx, fy, cx, cy = rows[0]
            listing.metadata[f"camera_model/{sensor}"] = {
                "model": model,
                "fx": fx,
                "fy": fy,
                "cx": cx,
                "cy": cy,
                "G_camera_image": " ".join(v for row in rows[1:5] for v in row),
            }
            listing.attachments.append(Attachment(f"models/{model}.txt", text.encode(), "text/plain"))
            lut = models / f"{model}_distortion_lut.bin"
            if present(lut):
                listing.attachments.append(
                    Attachment(f"models/{lut.name}", read_bytes(lut), "application/octet-stream")
                )
        if absent:
            warn(f"{models}: no camera model {', '.join(absent)} (left out)")

    @staticmethod
    def _camera_intrinsics(listing: Listing) -> dict[str, CameraModel]:
        """The pinhole model of each camera with a `camera_model/<sensor>` record (--models), its image
        size from the first frame's PNG header."""
        out = {}
        for sensor in CAMERA_MODELS:
            meta = listing.metadata.get(f"camera_model/{sensor}")
            first = next((f for f in listing.frames if f.sensor == sensor), None)
            if meta is None or first is None:
                continue
            size = png_size(Path(first.path))
            if size is None:
                continue
            fx, fy, cx, cy = (float(meta[k]) for k in ("fx", "fy", "cx", "cy"))
            out[sensor] = CameraModel(fx, fy, cx, cy, size[0], size[1], "plumb_bob", (0.0,) * 5)
        return out

    @staticmethod
    def _odometry_messages(listing: Listing, topic: str, source: str, src: np.ndarray, rel: np.ndarray,
                           ext: dict[str, tuple[float, ...]], kept: np.ndarray) -> None:
        """`/vo` (frame `odom`) or `/radar_odometry` (frame `radar_odom`): the relative motions chained into
        base_link poses in a frame that is base_link at the table's first row."""
        from unloc_core import geometry
        from unloc_stream.frames import odometry_chain

        motions = rel
        if source == "radar_odometry":  # the table moves the radar frame: T_v = G_vr · T_r · inv(G_vr)
            if "radar" not in ext:
                return
            g_vr = sensor_pose_in_vehicle("radar", ext["radar"])
            motions = g_vr[None] @ rel @ geometry.invert_se3(g_vr)[None]
        chain = odometry_chain(motions, NativeFrames("frd", "frd", ""))[1:]
        frame = "odom" if source == "vo" else "radar_odom"
        pos, quat = geometry.matrix_to_pose(chain)
        for k, (s, keep) in enumerate(zip(src.tolist(), kept.tolist(), strict=True)):
            if keep:
                t = int(s) * 1000
                listing.messages.append(
                    Message(topic, fm.POSE_IN_FRAME, fm.pose_in_frame(t, frame, pos[k], quat[k]), t))

    def _utm_zone(self, ins_path: Path) -> str:
        import io

        with io.BufferedReader(open_regular(ins_path)) as f:
            f.readline()
            row = f.readline().decode("utf-8", errors="replace").split(",")
        return row[8] if len(row) > 8 else ""

    # --- pose channels ---------------------------------------------------------------------------

    def _ins_messages(
        self, listing: Listing, ins: InsTable, traj: Trajectory, keep_rows: Callable[[np.ndarray], np.ndarray]
    ) -> None:
        from unloc_core import geometry

        keep = keep_rows(ins.t_us * 1000)
        if not keep.any():
            return
        t_ns = ins.t_us[keep] * 1000
        body = geometry.pose_to_matrix(traj.positions[keep], traj.quats_xyzw[keep]) @ traj.body_to_vehicle
        pos, quat = geometry.matrix_to_pose(body)
        lla = ins.lla[keep]
        for k, t in enumerate(t_ns):
            t = int(t)
            listing.messages.append(
                Message(
                    topics.INS_POSE,
                    fm.POSE_IN_FRAME,
                    fm.pose_in_frame(t, NATIVE_WORLD, pos[k], quat[k]),
                    t,
                )
            )
            listing.messages.append(
                Message(
                    topics.INS_FIX,
                    fm.LOCATION_FIX,
                    fm.location_fix(t, "ins", lla[k, 0], lla[k, 1], lla[k, 2]),
                    t,
                )
            )

    def _gps_messages(
        self, listing: Listing, path: Path, keep_rows: Callable[[np.ndarray], np.ndarray], skipped: list[str]
    ) -> None:
        table = read_pose_table(
            path, GPS_HEADER, ("timestamp",),
            ("latitude", "longitude", "altitude", "latitude_sigma", "longitude_sigma", "altitude_sigma"),
            self.options.skip_bad, skipped,
        )
        t_ns = table.times[:, 0] * 1000
        keep = keep_rows(t_ns)
        for t, (lat, lon, alt, s_lat, s_lon, s_alt) in zip(t_ns[keep].tolist(), table.numbers[keep].tolist(),
                                                            strict=True):
            # LocationFix covariance is ENU: east = longitude sigma, north = latitude sigma.
            cov = np.diag([s_lon**2, s_lat**2, s_alt**2]).ravel()
            listing.messages.append(
                Message(
                    topics.GPS_FIX,
                    fm.LOCATION_FIX,
                    fm.location_fix(t, "ins", lat, lon, alt, cov, covariance_type=2),
                    t,
                )
            )


# --- decoders (run in worker processes) ----------------------------------------------------------


def png_size(path: Path) -> tuple[int, int] | None:
    """Width and height from a PNG file's header; None where the file is no PNG."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError:
        return None
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def decode_radar(frame: SourceFrame) -> DecodeResult:
    """The polar PNG unchanged on /radar (validated), and optionally its Cartesian preview."""
    data = read_bytes(frame.path)
    scan = navtech.parse_png(data, frame.path)
    out = DecodeResult(len(data))
    msg = fm.compressed_image(b"", "png", frame.timestamp_ns, frame.frame_id)
    out.add_with_data(frame.topic, fm.COMPRESSED_IMAGE, msg, data, frame.timestamp_ns)
    params = dict(frame.params)
    if params.get("cartesian"):
        png = navtech.cartesian_preview_png(scan, params["cart_resolution"], params["cart_width"])
        out.add(
            topics.RADAR_CARTESIAN,
            fm.COMPRESSED_IMAGE,
            fm.compressed_image(png, "png", frame.timestamp_ns, frame.frame_id),
            frame.timestamp_ns,
        )
    return out


def decode_velodyne_png(frame: SourceFrame) -> DecodeResult:
    """Raw HDL-32E PNG → PointCloud x y z intensity ring time (SDK geometry)."""
    data = read_bytes(frame.path)
    scan = velodyne.parse_png(data, frame.path)
    points = velodyne.raw_to_points(scan, frame.timestamp_ns // 1000)
    return point_cloud_result(frame, points, len(data))


def decode_velodyne_bin(frame: SourceFrame) -> DecodeResult:
    """Planar `.bin` → PointCloud x y z intensity."""
    data = read_bytes(frame.path)
    points = velodyne.parse_bin(data, frame.path)
    return point_cloud_result(frame, points, len(data))


def decode_bayer(frame: SourceFrame) -> DecodeResult:
    """Bayer PNG → RawImage with the mosaic unchanged (bayer_gbrg8 stereo, bayer_rggb8 mono)."""
    data = read_bytes(frame.path)
    image = decode_png_gray(data, frame.path)
    if image.shape[0] % 2 or image.shape[1] % 2:
        raise FormatError(
            f"{frame.path}: Bayer image is {image.shape[1]} × {image.shape[0]}, not of even size"
        )
    out = DecodeResult(len(data))
    encoding = dict(frame.params)["encoding"]
    msg, pixels = fm.raw_image_split(image, encoding, frame.timestamp_ns, frame.frame_id)
    out.add_with_data(frame.topic, fm.RAW_IMAGE, msg, pixels, frame.timestamp_ns)
    return out


SICK_DTYPE = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("intensity", "<f8")])
LDMRS_DTYPE = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8")])


def decode_sick(frame: SourceFrame) -> DecodeResult:
    """SICK `.bin` (float64 triples) → PointCloud in float64: LMS x y 0 reflectance, LD-MRS x y z."""
    data = read_bytes(frame.path)
    if len(data) % 24:
        raise FormatError(f"{frame.path}: byte {len(data)}: size is not a multiple of 24 (float64 triples)")
    triples = np.frombuffer(data, dtype="<f8").reshape(-1, 3)
    if dict(frame.params).get("ldmrs"):
        points = np.empty(len(triples), dtype=LDMRS_DTYPE)
        points["x"], points["y"], points["z"] = triples[:, 0], triples[:, 1], triples[:, 2]
    else:
        points = np.empty(len(triples), dtype=SICK_DTYPE)
        points["x"], points["y"], points["z"] = triples[:, 0], triples[:, 1], 0.0
        points["intensity"] = triples[:, 2]
    return point_cloud_result(frame, points, len(data))


DATASET = OxfordDataset
