"""The car's sensor rig: extrinsics as on the real Oxford car and each sensor's world pose over time."""

from __future__ import annotations

import numpy as np

from tools.fixtures.oxford import OXFORD_EXTRINSICS
from tools.synth.route import Trajectory
from unloc_core.geometry import invert_se3, se3_from_xyzrpy

CAMERAS = ("mono_left", "mono_right", "mono_rear")
LIDARS = ("velodyne_left", "velodyne_right")
# The mono models' focal length (px) at the Grasshopper2's 1024-pixel width; scaled with the image size.
MONO_FOCAL_PX_AT_1024 = 400.0
# Image frame (x right, y down, z forward) → camera frame (x forward, y right, z down), the SDK's
# G_camera_image.
G_CAMERA_IMAGE = np.array([[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0],
                           [0.0, 0.0, 0.0, 1.0]])


def vehicle_from_sensor(name: str) -> np.ndarray:
    """G_vehicle_sensor (4×4): the sensor's pose in the vehicle (stereo) frame.

    The mono_* extrinsic files hold G_camera_vehicle (FORMATS §1.10), so they are inverted here.
    """
    g = se3_from_xyzrpy(np.asarray(OXFORD_EXTRINSICS[name], dtype=np.float64))
    return invert_se3(g) if name.startswith("mono_") else g


def sensor_poses(traj: Trajectory, name: str, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World rotations (N, 3, 3) and positions (N, 3) of a sensor at drive times t_s (s)."""
    rot_v, pos_v = traj.pose(t_s)
    g = vehicle_from_sensor(name)
    return rot_v @ g[:3, :3], pos_v + rot_v @ g[:3, 3]
