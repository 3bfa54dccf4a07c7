"""KITTI odometry: `sequences/NN/` with `velodyne/NNNNNN.bin` (interleaved x y z r float32), `times.txt`,
`calib.txt` and the poses `poses/NN.txt` (cam0 frame), turned into LiDAR-frame poses Tr⁻¹ · P · Tr."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from decimal import InvalidOperation
from pathlib import Path

import numpy as np

from unloc_stream.datasets.base import (
    Dataset,
    Listing,
    SourceFrame,
    StaticTransform,
    check_number,
    lidar_frames_in_window,
    present,
    require_sensor,
    time_in_range,
    window_text,
)
from unloc_stream.datasets.decoding import DecodeResult, read_bytes, read_into_message
from unloc_stream.datasets.pose_tables import (
    data_lines,
    increasing_rows,
    read_kitti_poses,
    row_ordinals,
    seconds_to_ns,
)
from unloc_stream.datasets.velodyne import XYZI_DTYPE
from unloc_stream.errors import ConfigError, FormatError, InputError
from unloc_stream.frames import NATIVE_VEHICLE, NativeFrames
from unloc_stream.mcap import foxglove_msgs as fm


def read_calib(path: Path) -> dict[str, np.ndarray]:
    """`calib.txt` lines `KEY: 12 floats` as 3×4 matrices."""
    if not present(path):
        raise FormatError(f"{path}: not found (a KITTI sequence has calib.txt)")
    out: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(read_bytes(path).decode("utf-8", errors="replace").splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        try:
            values = [float(v) for v in rest.split()]
        except ValueError:
            values = []
        if not sep or len(values) != 12:
            raise FormatError(f"{path}: line {lineno}: expected 'KEY: 12 numbers', got {line.strip()[:40]!r}")
        out[key.strip()] = np.array(values).reshape(3, 4)
    return out


def read_times(path: Path, skip_bad: bool = False, skipped: list[str] | None = None
               ) -> tuple[list[int], list[int]]:
    """`times.txt` (seconds from the sequence start, one per line) as ns, with line numbers; with
    `skip_bad` a bad or backwards line is left out and named in `skipped`."""
    if not present(path):
        raise FormatError(f"{path}: not found (a KITTI sequence has times.txt)")

    def parse(lineno: int, line: str) -> int:
        try:
            return seconds_to_ns(line)
        except InvalidOperation:
            raise FormatError(f"{path}: line {lineno}: not a time {line!r}") from None

    rows = increasing_rows(path, data_lines(path), parse, lambda t: t, skip_bad, skipped)
    return [t for _, t in rows], [n for n, _ in rows]


def homogeneous(m34: np.ndarray) -> np.ndarray:
    """3×4 [R|t] → 4×4."""
    out = np.eye(4)
    out[:3, :] = m34
    return out


def decode_kitti_bin(frame: SourceFrame) -> DecodeResult:
    """Interleaved N×4 float32 `.bin` → PointCloud x y z intensity (reflectance 0..1): the file's bytes
    are the cloud's `data` as they are, so they are read straight into the serialized message."""

    def message_for(size: int) -> fm.PointCloud:
        if size % 16:
            raise FormatError(f"{frame.path}: byte {size}: size is not a multiple of 16 (N × 4 float32)")
        return fm.point_cloud_split(np.empty(0, XYZI_DTYPE), frame.timestamp_ns, frame.frame_id)[0]

    data, size = read_into_message(frame.path, message_for)
    out = DecodeResult(size)
    out.messages.append((frame.topic, fm.POINT_CLOUD, data, frame.timestamp_ns))
    return out


@dataclass(frozen=True)
class KittiSettings:
    """KITTI's own conversion settings: the pose file and the time base."""

    poses: Path | None = None
    """The pose file (None: ../../poses/<seq>.txt where it is there)."""
    time_offset: float = 0.0
    """Seconds since the epoch added to times.txt (MCAP times are absolute)."""

    def __post_init__(self) -> None:
        check_number("--time-offset", self.time_offset, "a finite number of seconds", True)


class KittiDataset(Dataset):
    """One KITTI odometry sequence folder."""

    decode_in_workers = False  # a scan is float32 x y z i as stored: decoding is a copy
    settings_type = KittiSettings  # its --poses is the pcd group's flag
    name = "kitti"
    layout = (
        "a KITTI odometry sequence folder (sequences/NN) with velodyne/NNNNNN.bin, times.txt and calib.txt"
    )

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """KITTI's time base (times.txt counts from the sequence start)."""
        group = parser.add_argument_group("kitti")
        group.add_argument("--time-offset", type=float, metavar="S", default=argparse.SUPPRESS,
                           help="kitti: seconds since the epoch added to times.txt (MCAP times are absolute; "
                                f"default: {KittiSettings.time_offset})")

    def list(self) -> Listing:
        """Every times.txt line's scan, with the poses in the LiDAR frame when a pose file is there."""
        from unloc_core import geometry
        from unloc_stream.datasets.groundtruth import Trajectory

        require_sensor(self.options, "lidar", self.name)
        root, own = self.root, self.settings
        if not root.is_dir() or not (root / "velodyne").is_dir():
            raise InputError(f"{root}: no velodyne/ folder (expected {self.layout})")
        skipped: list[str] = []
        times, lines = read_times(root / "times.txt", self.options.skip_bad, skipped)
        scan_of = row_ordinals(root / "times.txt", lines)  # scan k is line k of times.txt
        calib = read_calib(root / "calib.txt")
        offset_s = float(own.time_offset)
        offset = seconds_to_ns(repr(offset_s))
        times = [t + offset for t in times]
        outside = next((k for k, t in enumerate(times) if not time_in_range(t)), None)
        if outside is not None:
            raise ConfigError(f"--time-offset {offset_s}: puts the scan of {root / 'times.txt'} line "
                             f"{lines[outside]} at {times[outside]} ns, outside the times a conversion can "
                             "write (0..2^63-1 ns)")
        poses_path = own.poses
        if poses_path is None:  # from the absolute path: `.` inside sequences/00 has a name and parents
            guess = self.source.parent.parent / "poses" / f"{self.source.name}.txt"
            poses_path = guess if present(guess) else None
        trajectory = None
        if poses_path is not None:
            poses_path = Path(poses_path)
            if "Tr" not in calib:
                raise FormatError(
                    f"{root / 'calib.txt'}: no 'Tr:' line (the velodyne→cam0 transform; use the "
                    "calib.txt of data_odometry_calib.zip)"
                )
            cam, pose_lines = read_kitti_poses(poses_path, self.options.skip_bad, skipped)
            n_poses, n_times = len(data_lines(poses_path)), len(data_lines(root / "times.txt"))
            if n_poses != n_times:
                raise FormatError(f"{poses_path}: {n_poses} poses but times.txt has {n_times} lines")
            pose_of = dict(zip(row_ordinals(poses_path, pose_lines), cam, strict=True))
            both = [i for i, k in enumerate(scan_of) if k in pose_of]  # a scan needs its time and its pose
            times, lines = [times[i] for i in both], [lines[i] for i in both]
            scan_of = [scan_of[i] for i in both]
            tr = homogeneous(calib["Tr"])
            lidar = geometry.invert_se3(tr)[None] @ np.array([pose_of[k] for k in scan_of]) @ tr[None]
            trajectory = Trajectory.from_matrices(np.array(times, dtype=np.int64), lidar, "poses")
        rows = [
            (t, root / "velodyne" / f"{k:06d}.bin", ln)
            for k, t, ln in zip(scan_of, times, lines, strict=True)
        ]
        frames = lidar_frames_in_window(
            self.options, rows, root / "times.txt", f"{__name__}:decode_kitti_bin", skipped
        )
        if not frames:
            raise FormatError(f"{root}: no scans inside {window_text(self.options)}")
        listing = Listing(frames=frames, skipped=skipped, trajectory=trajectory)
        listing.transforms = [
            StaticTransform(NATIVE_VEHICLE, "lidar", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        ]
        if "Tr" in calib:
            p, q = geometry.matrix_to_pose(geometry.invert_se3(homogeneous(calib["Tr"])))
            listing.transforms.append(StaticTransform(NATIVE_VEHICLE, "camera_0", tuple(p), tuple(q)))
        listing.metadata["dataset"] = {
            "name": "kitti",
            "source": self.source.name,
            "vehicle_frame": "the Velodyne frame (poses are Tr⁻¹ · P · Tr)",
            "time": "times.txt + --time-offset",
        }
        listing.native = NativeFrames("flu", "flu", "the Velodyne frame at the first scan", local=True)
        listing.metadata["calibration"] = {
            k: " ".join(repr(float(v)) for v in m.ravel()) for k, m in calib.items()
        }
        return listing


DATASET = KittiDataset
