"""Topic names used everywhere (MCAP and Zenoh), and the rule that maps a topic to a Zenoh key."""

from __future__ import annotations

DEFAULT_PREFIX = "unloc/car"

TF_STATIC = "/tf_static"
SAMPLES = "/unloc/samples"
INS_POSE = "/gps/ins"
INS_FIX = "/gps/fix"
GPS_FIX = "/gps/gps"
VO = "/vo"
RADAR_ODOMETRY = "/radar_odometry"
RADAR_CARTESIAN = "/radar/cartesian"

WORLD_FRAME = "world"
VEHICLE_FRAME = "vehicle"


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
