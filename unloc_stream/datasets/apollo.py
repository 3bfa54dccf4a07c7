"""Apollo-SouthBay: a session folder with `pcds/<frame_id>.pcd` and `poses/gt_poses.txt`.

`gt_poses.txt` rows are `frame_id timestamp x y z qx qy qz qw` (seconds; quaternion scalar last), the pose
of the LiDAR in the world. A route or split folder is searched for the one session below it.
"""

from __future__ import annotations

from decimal import InvalidOperation
from pathlib import Path

import numpy as np

from unloc_stream.datasets.base import (
    Dataset,
    Listing,
    StaticTransform,
    check_table_numbers,
    lidar_frames_in_window,
    present,
    require_sensor,
    source_path,
    time_in_range,
    window_text,
    zero_quaternion,
)
from unloc_stream.datasets.pose_tables import (
    TUM_NAMES,
    check_row_time,
    data_lines,
    increasing_rows,
    seconds_to_ns,
)
from unloc_stream.errors import FormatError, InputError
from unloc_stream.frames import NATIVE_VEHICLE, NativeFrames

DECODER = "unloc_stream.datasets.pcd:decode_pcd"


def find_sessions(root: Path) -> list[Path]:
    """Folders at or below `root` that hold both `pcds/` and `poses/` (as the loaders recurse)."""
    if (root / "pcds").is_dir() and (root / "poses").is_dir():
        return [root]
    out: list[Path] = []
    for child in sorted(p for p in root.iterdir() if p.is_dir()):
        out.extend(find_sessions(child))
    return out


def read_gt_poses(path: Path, skip_bad: bool = False, skipped: list[str] | None = None
                  ) -> tuple[list[int], list[int], np.ndarray, list[int]]:
    """frame ids, times ns, (N, 4, 4) T_world_lidar and line numbers of `gt_poses.txt`; with `skip_bad`
    a bad row is left out (its scan with it) and named in `skipped`."""
    if not present(path):
        raise FormatError(f"{path}: not found (an Apollo session has poses/gt_poses.txt)")
    rows = increasing_rows(path, data_lines(path), lambda n, text: _pose_row(path, n, text), lambda r: r[1],
                           skip_bad, skipped)
    return ([fid for _, (fid, _, _) in rows], [t for _, (_, t, _) in rows],
            np.array([m for _, (_, _, m) in rows]).reshape(-1, 4, 4), [n for n, _ in rows])


def _pose_row(path: Path, lineno: int, line: str) -> tuple[int, int, np.ndarray]:
    """One `frame_id timestamp x y z qx qy qz qw` row: the frame id, its time (ns) and T_world_lidar."""
    from unloc_core import geometry

    fields = line.split()
    if len(fields) != 9:
        raise FormatError(
            f"{path}: line {lineno}: {len(fields)} values, expected 9 (frame_id timestamp x y z qx qy qz qw)"
        )
    try:
        fid = int(fields[0])
        t = seconds_to_ns(fields[1])
        v = [float(x) for x in fields[2:]]
    except (ValueError, InvalidOperation):
        raise FormatError(f"{path}: line {lineno}: malformed row {line.strip()!r}") from None
    check_table_numbers(f"{path}: line {lineno}", TUM_NAMES, fields[2:], v)
    check_row_time(path, lineno, t)
    try:  # the numbers are finite (check_table_numbers), so only a zero norm is left to refuse
        return fid, t, geometry.pose_to_matrix(v[:3], geometry.canonical_quat(np.array(v[3:])))
    except ValueError:
        raise zero_quaternion(f"{path}: line {lineno}", v[3:]) from None


class ApolloDataset(Dataset):
    """One Apollo-SouthBay session (MapData, TrainData or TestData)."""

    name = "apollo"
    layout = "an Apollo-SouthBay session folder with pcds/<frame_id>.pcd and poses/gt_poses.txt"

    def list(self) -> Listing:
        """Every pose row's scan, in time order, with the pose table as the ground truth."""
        from unloc_stream.datasets.groundtruth import Trajectory

        require_sensor(self.options, "lidar", self.name)
        if not self.root.is_dir():
            raise InputError(f"{self.root}: not a folder (expected {self.layout})")
        sessions = find_sessions(self.root)
        if not sessions:
            raise FormatError(f"{self.root}: no folder with pcds/ and poses/ inside (expected {self.layout})")
        if len(sessions) > 1:
            names = ", ".join(str(s.relative_to(self.root)) for s in sessions[:6])
            raise FormatError(f"{self.root}: holds {len(sessions)} sessions ({names}); convert one at a time")
        session = sessions[0]
        pose_path = session / "poses" / "gt_poses.txt"
        skipped: list[str] = []
        ids, times, mats, lines = read_gt_poses(pose_path, self.options.skip_bad, skipped)
        if len(ids) < 2:
            raise FormatError(f"{pose_path}: needs at least 2 poses, has {len(ids)}")
        outside = next((k for k, t in enumerate(times) if not time_in_range(t)), None)
        if outside is not None:
            raise FormatError(f"{pose_path}: line {lines[outside]}: time {times[outside]} ns is outside the "
                             "times a conversion can write (0..2^63-1 ns)")
        scans = [session / "pcds" / f"{fid}.pcd" for fid in ids]
        rows = list(zip(times, scans, lines, strict=True))
        frames = lidar_frames_in_window(self.options, rows, pose_path, DECODER, skipped)
        if not frames:
            raise FormatError(f"{session}: no scans inside {window_text(self.options)}")
        listing = Listing(
            frames=frames,
            skipped=skipped,
            trajectory=Trajectory.from_matrices(np.array(times, dtype=np.int64), mats, "poses"),
        )
        listing.transforms = [
            StaticTransform(NATIVE_VEHICLE, "lidar", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        ]
        listing.metadata["dataset"] = {
            "name": "apollo",
            "source": str(source_path(session).relative_to(self.source.parent)),
            "vehicle_frame": "the LiDAR frame (gt_poses are T_world_lidar)",
            "time": "gt_poses.txt timestamps (seconds) × 1e9",
        }
        listing.native = NativeFrames("enu", "flu", "gt_poses.txt's world (UTM-like; no zone given)")
        return listing


DATASET = ApolloDataset
