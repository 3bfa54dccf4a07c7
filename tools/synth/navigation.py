"""The navigation files of a drive: `gps/ins.csv` (50 Hz INS poses), `gps/gps.csv` and `vo/vo.csv`.

The INS rows are the pose of the INS frame (G_vehicle_ins from the extrinsics), exact with respect
to the simulated motion, so they are the ground truth. Latitude/longitude come from an
equirectangular approximation around Oxford's reference fix (`town.ORIGIN_*`); northing/easting
are exact UTM-like metres; down = −altitude.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from tools.fixtures.oxford import write_gps_csv, write_ins_csv, write_vo_csv
from tools.synth.rig import sensor_poses
from tools.synth.route import Trajectory
from tools.synth.town import (
    GROUND_ALTITUDE_M,
    ORIGIN_EASTING,
    ORIGIN_LATITUDE,
    ORIGIN_LONGITUDE,
    ORIGIN_NORTHING,
)
from unloc_core.geometry import xyzrpy_from_se3

EARTH_RADIUS_M = 6378137.0


def to_world(local: np.ndarray) -> np.ndarray:
    """Town-frame points (N, 3) → world (northing, easting, down)."""
    return np.asarray(local, dtype=np.float64) + np.array([ORIGIN_NORTHING, ORIGIN_EASTING,
                                                          -GROUND_ALTITUDE_M])


def lat_lon(northing: np.ndarray, easting: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Equirectangular latitude/longitude (deg) of world metres around the Oxford reference fix."""
    lat = ORIGIN_LATITUDE + np.degrees((northing - ORIGIN_NORTHING) / EARTH_RADIUS_M)
    lon = ORIGIN_LONGITUDE + np.degrees(
        (easting - ORIGIN_EASTING) / (EARTH_RADIUS_M * np.cos(np.radians(ORIGIN_LATITUDE))))
    return lat, lon


def ins_world_poses(traj: Trajectory, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """INS-frame world positions (N, 3) and roll/pitch/yaw (N, 3) at drive times t_s."""
    rot, pos = sensor_poses(traj, "ins", t_s)
    return to_world(pos), Rotation.from_matrix(rot).as_euler("xyz")


def write_ins(path: Path, traj: Trajectory, stamps_us: np.ndarray, t0_us: int) -> None:
    """Write `gps/ins.csv` at the given stamps."""
    t_s = (stamps_us - t0_us) / 1e6
    pos, rpy = ins_world_poses(traj, t_s)
    vel = np.gradient(pos, t_s, axis=0)
    lat, lon = lat_lon(pos[:, 0], pos[:, 1])
    write_ins_csv(path, stamps_us, lat, lon, -pos[:, 2], pos[:, 0], pos[:, 1], pos[:, 2],
                  vel[:, 0], vel[:, 1], vel[:, 2], rpy[:, 0], rpy[:, 1], rpy[:, 2])


def write_gps(path: Path, traj: Trajectory, stamps_us: np.ndarray, t0_us: int,
              rng: np.random.Generator) -> None:
    """Write `gps/gps.csv`: the INS antenna position with metre-level GNSS noise."""
    t_s = (stamps_us - t0_us) / 1e6
    pos, _ = ins_world_poses(traj, t_s)
    noisy = pos + rng.normal(0.0, [1.2, 1.2, 2.0], pos.shape)
    lat, lon = lat_lon(noisy[:, 0], noisy[:, 1])
    n = len(stamps_us)
    write_gps_csv(path, stamps_us, rng.integers(7, 13, n), lat, lon, -noisy[:, 2],
                  np.full(n, 1.2), np.full(n, 1.2), np.full(n, 2.0), noisy[:, 0], noisy[:, 1], noisy[:, 2])


def write_vo(path: Path, traj: Trajectory, stamps_us: np.ndarray, t0_us: int,
             rng: np.random.Generator) -> None:
    """Write `vo/vo.csv`: each later stereo frame in the earlier one, with a little VO drift."""
    t_s = (stamps_us - t0_us) / 1e6
    rot, pos = traj.pose(t_s)
    T = np.tile(np.eye(4), (len(t_s), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = rot, pos
    rel = np.linalg.inv(T[:-1]) @ T[1:]
    xyzrpy = xyzrpy_from_se3(rel)
    xyzrpy[:, :3] *= 1 + rng.normal(0.0, 0.004, (len(rel), 1))
    xyzrpy[:, :3] += rng.normal(0.0, 0.002, (len(rel), 3))
    xyzrpy[:, 3:] += rng.normal(0.0, 0.0003, (len(rel), 3))
    write_vo_csv(path, stamps_us[1:], stamps_us[:-1], xyzrpy)
