"""Topic names used everywhere (MCAP and Zenoh), and the rule that maps a topic to a Zenoh key."""

from __future__ import annotations

DEFAULT_PREFIX = "unloc/car"

TF_STATIC = "/tf_static"
TF = "/tf"
SAMPLES = "/unloc/samples"
INS_POSE = "/gps/ins"
INS_FIX = "/gps/fix"
GPS_FIX = "/gps/gps"
VO = "/vo"
RADAR_ODOMETRY = "/radar_odometry"
RADAR_CARTESIAN = "/radar/cartesian"

WORLD_FRAME = "map"
"""The fixed frame of every pose (REP-105 `map`: ENU, z up, a local origin)."""
VEHICLE_FRAME = "base_link"
"""The vehicle frame (REP-103: x forward, y left, z up); the sensors hang under it on /tf_static."""
ODOM_FRAME = "odom"
"""The frame of the dataset's visual odometry (/vo): base_link at its first row."""


def estimate_frame(name: str) -> str:
    """The frame an estimate places the vehicle at (`base_link/fused`), a child of `map` on /tf."""
    return f"{VEHICLE_FRAME}/{name}"


def sensor_topic(sensor: str) -> str:
    """The topic of a sensor's frames: `/velodyne_left`, `/radar`, `/mono_left`, ..."""
    return f"/{sensor}"


def ground_truth_topic(sensor: str) -> str:
    """The per-frame ground-truth pose (PoseInFrame) of one sensor's frames."""
    return f"/ground_truth/{sensor}"


def estimate_topic(combination: str) -> str:
    """unloc.PoseEstimate of one sensor combination (`fused`, `L1`, `L1+C1+R`, or a worker name)."""
    return f"/unloc/estimate/{combination}"


def estimate_pose_topic(combination: str) -> str:
    """foxglove.PoseInFrame twin of `estimate_topic`, so Foxglove draws it against the truth."""
    return f"/unloc/pose/{combination}"


def estimate_fix_topic(combination: str) -> str:
    """foxglove.LocationFix twin of `estimate_topic`, where the map has a geographic origin (Map panel)."""
    return f"/unloc/fix/{combination}"


def worker_status_topic(name: str) -> str:
    """unloc.WorkerStatus published periodically by a live worker."""
    return f"/unloc/worker/{name}/status"


def topic_to_key(topic: str, prefix: str = DEFAULT_PREFIX) -> str:
    """`/velodyne_left` with prefix `unloc/car` is the Zenoh key `unloc/car/velodyne_left`."""
    if not topic.startswith("/"):
        raise ValueError(f"topic {topic!r} must start with '/'")
    return f"{prefix.rstrip('/')}{topic}"


def key_to_topic(key: str, prefix: str = DEFAULT_PREFIX) -> str:
    """Inverse of `topic_to_key`; ValueError when the key is outside the prefix."""
    head = prefix.rstrip("/") + "/"
    if not key.startswith(head):
        raise ValueError(f"key {key!r} is not under prefix {prefix!r}")
    return "/" + key[len(head):]
