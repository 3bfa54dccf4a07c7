"""The paper's common ground truth: vehicle poses at every frame's own stamp and KD-tree sample groups.

A `Trajectory` holds the pose source (INS, integrated VO / radar odometry, or a dataset's pose table)
and a constant offset that turns the source's body frame into the vehicle frame. Poses are
interpolated with true division (linear position, slerp rotation) at each frame's timestamp; for each
anchor frame (radar, else LiDAR) the nearest frame of every other sensor by position is found with a
KD-tree (scipy's cKDTree), and the group shares the anchor's pose.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from unloc_core import geometry

ANCHOR_PREFERENCE = (
    "radar",
    "velodyne_left",
    "velodyne_right",
    "lidar",
    "stereo_centre",
    "mono_left",
    "mono_right",
    "mono_rear",
    "stereo_left",
    "stereo_right",
)
"""Which sensor anchors the groups: radar when present, else a LiDAR, else a camera."""


@dataclass
class Trajectory:
    """Source poses T_world_body at times_ns; the vehicle pose is T_world_body · body_to_vehicle."""

    times_ns: np.ndarray
    positions: np.ndarray
    quats_xyzw: np.ndarray
    source: str
    body_to_vehicle: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        self.times_ns = np.asarray(self.times_ns, dtype=np.int64)
        self.positions = np.asarray(self.positions, dtype=np.float64).reshape(-1, 3)
        self.quats_xyzw = np.asarray(self.quats_xyzw, dtype=np.float64).reshape(-1, 4)
        if not (len(self.times_ns) == len(self.positions) == len(self.quats_xyzw)):
            raise ValueError("trajectory times, positions and orientations differ in length")
        if len(self.times_ns) < 2:
            raise ValueError(f"{self.source} trajectory needs at least two poses, has {len(self.times_ns)}")
        if np.any(np.diff(self.times_ns) <= 0):
            i = int(np.argmax(np.diff(self.times_ns) <= 0)) + 1
            raise ValueError(f"{self.source} pose times do not increase at pose {i}")

    @classmethod
    def from_matrices(
        cls, times_ns: np.ndarray, poses: np.ndarray, source: str, body_to_vehicle: np.ndarray | None = None
    ) -> Trajectory:
        """Build from (N, 4, 4) T_world_body matrices."""
        pos, quat = geometry.matrix_to_pose(np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4))
        return cls(times_ns, pos, quat, source, np.eye(4) if body_to_vehicle is None else body_to_vehicle)

    def covers(self, times_ns: np.ndarray) -> np.ndarray:
        """Mask of the times inside the pose table's time range (others cannot be interpolated)."""
        t = np.asarray(times_ns, dtype=np.int64)
        return (t >= self.times_ns[0]) & (t <= self.times_ns[-1])

    def vehicle_poses(self, times_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vehicle positions (N, 3) and quaternions (N, 4) at times inside the range."""
        t = np.atleast_1d(np.asarray(times_ns, dtype=np.int64))
        if t.size == 0:
            return np.zeros((0, 3)), np.zeros((0, 4))
        pos, quat = geometry.interpolate_poses(self.times_ns, self.positions, self.quats_xyzw, t)
        pos = np.atleast_2d(pos)
        quat = np.atleast_2d(quat)
        if np.allclose(self.body_to_vehicle, np.eye(4)):
            return pos, quat
        mats = geometry.pose_to_matrix(pos, quat) @ self.body_to_vehicle
        return geometry.matrix_to_pose(mats)


def integrate_relative(
    source_ns: np.ndarray,
    dest_ns: np.ndarray,
    rel: np.ndarray,
    source: str,
    body_to_vehicle: np.ndarray | None = None,
) -> Trajectory:
    """Chain relative poses T_dest_src (rows ascending in source time) into absolute poses.

    The first row's destination is the origin (identity); each row's source gets abs_prev · rel, as the
    Oxford SDK integrates `vo.csv` and `radar_odometry.csv`.
    """
    src = np.asarray(source_ns, dtype=np.int64)
    dst = np.asarray(dest_ns, dtype=np.int64)
    rel = np.asarray(rel, dtype=np.float64).reshape(-1, 4, 4)
    if len(src) == 0:
        raise ValueError(f"{source}: no relative poses")
    times = [int(dst[0])]
    poses = [np.eye(4)]
    for s, r in zip(src, rel, strict=True):
        if s <= times[-1]:
            raise ValueError(f"{source}: source time {int(s)} does not increase")
        poses.append(poses[-1] @ r)
        times.append(int(s))
    return Trajectory.from_matrices(np.array(times), np.stack(poses), source, body_to_vehicle)


@dataclass(frozen=True)
class FramePoses:
    """The ground truth of one sensor's frames: which frames are covered and their vehicle poses."""

    times_ns: np.ndarray
    covered: np.ndarray
    positions: np.ndarray
    quats_xyzw: np.ndarray


def frame_poses(trajectory: Trajectory, times_ns: np.ndarray) -> FramePoses:
    """Each frame positioned at its own stamp (frames outside the pose range are left uncovered)."""
    t = np.asarray(times_ns, dtype=np.int64)
    covered = trajectory.covers(t)
    pos, quat = trajectory.vehicle_poses(t[covered])
    return FramePoses(t, covered, pos.reshape(-1, 3), quat.reshape(-1, 4))


def choose_anchor(sensors: list[str] | tuple[str, ...]) -> str:
    """The anchor sensor of the groups among the sensors that have frames."""
    for name in ANCHOR_PREFERENCE:
        if name in sensors:
            return name
    raise ValueError(f"no sensor that can anchor sample groups among {', '.join(sensors) or 'none'}")


def _pose_json(position: np.ndarray, quat: np.ndarray) -> dict[str, dict[str, float]]:
    p = [float(v) for v in position]
    q = [float(v) for v in quat]
    return {
        "position": {"x": p[0], "y": p[1], "z": p[2]},
        "orientation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]},
    }


def build_samples(
    trajectory: Trajectory,
    poses: Mapping[str, FramePoses],
    sensor_topics: Mapping[str, str],
    anchor: str,
    max_gap_ns: int | None = 1_000_000_000,
    frame_id: str = "map",
) -> list[dict]:
    """unloc.Sample groups: every covered anchor frame with the nearest-by-position frame of each sensor.

    With `max_gap_ns`, a candidate must also lie within that time of the anchor (so a stop or a second
    pass over the same place does not pair frames seconds apart); a sensor with no such frame is left out
    of that group. Anchors outside the pose range are dropped.
    """
    if anchor not in poses:
        raise ValueError(f"anchor sensor {anchor!r} has no frames")
    a = poses[anchor]
    a_times = a.times_ns[a.covered]
    # One batched KD-tree query per sensor: the k nearest frames of every anchor at once.
    candidates: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
    for sensor, fp in poses.items():
        n = fp.positions.shape[0]
        if sensor == anchor or n == 0:
            continue
        from scipy.spatial import cKDTree  # slow to import; a lone sensor needs none

        nearest = 1 if max_gap_ns is None else min(n, 8)
        dist, idx = cKDTree(fp.positions).query(a.positions, k=list(range(1, nearest + 1)))
        candidates[sensor] = (dist, idx, fp.times_ns[fp.covered], fp.positions)
    samples: list[dict] = []
    for k in range(a_times.shape[0]):
        t_a = int(a_times[k])
        p_a = a.positions[k]
        frames = {anchor: {"topic": sensor_topics[anchor], "timestamp_ns": t_a, "distance_m": 0.0}}
        for sensor, (dist, idx, times, positions) in candidates.items():
            hit = _nearest(dist[k], idx[k], times, positions, p_a, t_a, max_gap_ns)
            if hit is not None:
                j, distance = hit
                frames[sensor] = {
                    "topic": sensor_topics[sensor],
                    "timestamp_ns": int(times[j]),
                    "distance_m": float(distance),
                }
        samples.append(
            {
                "index": len(samples),
                "timestamp_ns": t_a,
                "anchor": anchor,
                "frame_id": frame_id,
                "pose": _pose_json(p_a, a.quats_xyzw[k]),
                "source": trajectory.source,
                "frames": dict(sorted(frames.items())),
            }
        )
    return samples


def _nearest(
    dist: np.ndarray,
    idx: np.ndarray,
    times: np.ndarray,
    positions: np.ndarray,
    p: np.ndarray,
    t: int,
    max_gap_ns: int | None,
) -> tuple[int, float] | None:
    """Index and distance of the nearest frame by position (within the time gap when one is set).

    `dist` and `idx` are the KD-tree's nearest frames of this anchor, nearest first.
    """
    if max_gap_ns is None:
        return int(idx[0]), float(dist[0])
    for d, j in zip(dist, idx, strict=True):
        if abs(int(times[j]) - t) <= max_gap_ns:
            return int(j), float(d)
    lo = int(np.searchsorted(times, t - max_gap_ns, side="left"))
    hi = int(np.searchsorted(times, t + max_gap_ns, side="right"))
    if hi <= lo:
        return None
    d = np.linalg.norm(positions[lo:hi] - p[None, :], axis=1)
    j = int(np.argmin(d))
    return lo + j, float(d[j])
