"""Coordinate frames by REP-103/105: how a dataset's own world and vehicle frames become `map` and
`base_link`, and what a converted file records about them.

`map` is ENU (x east, y north, z up) with a local origin where the world is UTM-like (the corner of the
100 km grid square of the first ground-truth pose, so every drive of one place shares one map), or the
start of the drive's odometry where the world is local. `base_link` is x forward, y left, z up. Sensor
frames keep their own axes (their payloads are unchanged); `/tf_static` places them under `base_link`, and
each camera has `<camera>_optical` (z forward, x right, y down) under it. A rigid change of frame leaves
every translation and rotation error as it was.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from unloc_core import geometry
from unloc_stream import topics
from unloc_stream.utm import parse_zone, utm_to_wgs84

if TYPE_CHECKING:
    from unloc_stream.datasets.base import Listing, StaticTransform

NATIVE_WORLD = "world"
"""The world frame of files converted before REP-103 frames (and of a dataset's own poses)."""
NATIVE_VEHICLE = "vehicle"
"""The vehicle frame of files converted before REP-103 frames (and of a dataset's own extrinsics)."""
GRID_M = 100_000.0
"""The map origin of a UTM-like world: the first pose's x and y rounded toward zero to this (m), the corner
of its 100 km UTM grid square."""
METADATA = "frames"
"""The MCAP metadata record that says how the file's frames are laid out."""

# Each rotation takes coordinates in the named axes to their REP-103 counterpart (ENU or FLU).
AXES: dict[str, np.ndarray] = {
    "ned": np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]),  # x north, y east, z down
    "frd": np.diag([1.0, -1.0, -1.0]),  # x forward, y right, z down
    "enu": np.eye(3),
    "flu": np.eye(3),
}
AXES_TEXT = {
    "ned": "x north, y east, z down",
    "frd": "x forward, y right, z down",
    "enu": "x east, y north, z up",
    "flu": "x forward, y left, z up",
}
# The rotation of `<camera>_optical` (z forward, x right, y down) in a camera frame of the named axes.
OPTICAL_IN: dict[str, np.ndarray] = {
    "frd": np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
    "flu": np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]),
    "optical": np.eye(3),
}


def optical_frame(camera_frame: str) -> str:
    """The optical frame of a camera frame: `mono_left` -> `mono_left_optical`."""
    return f"{camera_frame}_optical"


def calibration_topic(camera: str) -> str:
    """The foxglove.CameraCalibration topic of a camera: `/mono_left/calibration`."""
    return f"{topics.sensor_topic(camera)}/calibration"


@dataclass(frozen=True)
class CameraModel:
    """A camera's pinhole intrinsics (px) and image size, for foxglove.CameraCalibration."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion_model: str = ""
    """"" where the images are undistorted by other means (Oxford's look-up tables) or have none."""
    distortion: tuple[float, ...] = ()


@dataclass(frozen=True)
class NativeFrames:
    """A dataset's own frames: the axes of its world and vehicle frames, and whether the world is UTM."""

    world_axes: str
    vehicle_axes: str
    world: str
    """The world in words (recorded in the file's `frames` metadata)."""
    utm_zone: str = ""
    """The UTM zone (`30U`) where the world's x, y are UTM easting/northing (or northing/easting)."""
    local: bool = False
    """The world starts at the drive (odometry): the map origin is the world's, not a grid corner."""
    camera_axes: str = "frd"
    """The axes of the camera frames (frd, flu, or optical where they are already optical frames)."""
    cameras: dict[str, CameraModel] = field(default_factory=dict)
    """Intrinsics per camera sensor, where the dataset has them."""

    def base_in_vehicle(self) -> np.ndarray:
        """T_vehicle_base_link (4x4): base_link has the vehicle frame's origin and FLU axes."""
        out = np.eye(4)
        out[:3, :3] = AXES[self.vehicle_axes].T
        return out

    def map_from_world(self, first_position: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """T_map_world (4x4) and the map origin in ENU world coordinates (3,)."""
        rot = AXES[self.world_axes]
        origin = np.zeros(3)
        if not self.local and first_position is not None:
            enu = rot @ np.asarray(first_position, dtype=np.float64)
            origin[:2] = np.trunc(enu[:2] / GRID_M) * GRID_M  # toward zero: a small world keeps 0
        out = np.eye(4)
        out[:3, :3] = rot
        out[:3, 3] = -origin
        return out, origin


REP103 = NativeFrames("enu", "flu", "ENU (REP-103)")
"""A dataset whose poses already follow REP-103 (ENU world, FLU vehicle)."""


def _pose(matrix: np.ndarray) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    p, q = geometry.matrix_to_pose(matrix)
    return (float(p[0]), float(p[1]), float(p[2])), (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def _matrix(tf: StaticTransform) -> np.ndarray:
    return geometry.pose_to_matrix(np.asarray(tf.translation), np.asarray(tf.rotation_xyzw))


def map_text(native: NativeFrames) -> str:
    """The map frame in words: ENU, or the drive's start (odometry, KITTI), or a source's own local map."""
    if not native.local:
        return "ENU: x east, y north, z up"
    if native.world_axes in ("frd", "flu"):
        return "the drive's start, x forward, y left, z up (no geographic origin)"
    return f"{native.world}, x east, y north, z up (no geographic origin)"


def metadata(native: NativeFrames, origin: np.ndarray) -> dict[str, str]:
    """The `frames` metadata record: the tree, the map's origin and what the dataset's own frames were."""
    geographic = bool(native.utm_zone) and not native.local
    out = {
        "convention": "REP-103/REP-105",
        "map": map_text(native),
        "base_link": "x forward, y left, z up, at the vehicle frame's origin",
        "optical": "<camera>_optical: z forward, x right, y down",
        "tree": "map -> base_link (/tf, ground truth); base_link -> sensors (/tf_static); "
                "map -> base_link/<estimate> (/tf, scored and live files)",
        "native_world": f"{native.world} ({AXES_TEXT[native.world_axes]})",
        "native_vehicle": AXES_TEXT[native.vehicle_axes],
        "native_world_axes": native.world_axes,
        "native_vehicle_axes": native.vehicle_axes,
        "map_origin_x": repr(float(origin[0])),
        "map_origin_y": repr(float(origin[1])),
        "map_origin_z": repr(float(origin[2])),
    }
    if geographic:
        out["utm_zone"] = native.utm_zone
        out["geographic_origin"] = (f"UTM zone {native.utm_zone}: easting {origin[0]:.0f} m, "
                                    f"northing {origin[1]:.0f} m")
    else:
        out["geographic_origin"] = "none: a local world" if native.local else "none: the UTM zone is unknown"
    return out


def to_rep103(listing: Listing, native: NativeFrames) -> None:
    """Rewrite a dataset listing in REP-103 frames: the ground truth as T_map_base_link, the extrinsics
    under base_link, an optical frame per camera, the dataset's world poses in `map`, a `/tf`
    `map -> base_link` at every ground-truth pose around the frames, and camera calibrations."""
    from unloc_stream.datasets.base import Message, StaticTransform
    from unloc_stream.datasets.groundtruth import Trajectory
    from unloc_stream.mcap import foxglove_msgs as fm

    traj = listing.trajectory
    t_vb = native.base_in_vehicle()
    t_bv = geometry.invert_se3(t_vb)
    first = None
    if traj is not None:
        start = geometry.pose_to_matrix(traj.positions[:1], traj.quats_xyzw[:1]) @ traj.body_to_vehicle
        first = start[0, :3, 3]
    t_mw, origin = native.map_from_world(first)
    if traj is not None:
        mats = t_mw[None] @ geometry.pose_to_matrix(traj.positions, traj.quats_xyzw)
        listing.trajectory = traj = Trajectory.from_matrices(traj.times_ns, mats, traj.source,
                                                             traj.body_to_vehicle @ t_vb)
    placed = []
    for tf in listing.transforms:
        if tf.parent == NATIVE_VEHICLE:
            p, q = _pose(t_bv @ _matrix(tf))
            tf = StaticTransform(topics.VEHICLE_FRAME, tf.child, p, q)
        placed.append(tf)
    cameras = sorted({(f.sensor, f.frame_id) for f in listing.frames if _is_camera(f.sensor)})
    given = {tf.child for tf in placed}
    for _, frame in cameras:
        if optical_frame(frame) in given:  # the source places it (a bag exported by unloc)
            continue
        rot = np.eye(4)
        rot[:3, :3] = OPTICAL_IN[native.camera_axes]
        p, q = _pose(rot)
        placed.append(StaticTransform(frame, optical_frame(frame), p, q))
    messages = list(listing.messages)
    world = [k for k, m in enumerate(messages)
             if m.schema == fm.POSE_IN_FRAME and m.payload.frame_id == NATIVE_WORLD]
    if world:  # the dataset's own vehicle poses in its world (Oxford's /gps/ins), all at once
        poses = [messages[k].payload.pose for k in world]
        pos = np.array([[p.position.x, p.position.y, p.position.z] for p in poses])
        quat = np.array([[p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w] for p in poses])
        pos, quat = geometry.matrix_to_pose(t_mw[None] @ geometry.pose_to_matrix(pos, quat) @ t_vb[None])
        for k, p, q in zip(world, pos.reshape(-1, 3), quat.reshape(-1, 4), strict=True):
            m = messages[k]
            pose = fm.pose_in_frame(m.log_time_ns, topics.WORLD_FRAME, p, q)
            messages[k] = Message(m.topic, m.schema, pose, m.log_time_ns)
    placed += _odometry_frames(messages, traj)
    listing.transforms = placed
    if traj is not None and listing.frames:
        times = [listing.frames[0].timestamp_ns, listing.frames[-1].timestamp_ns,
                 *(m.log_time_ns for m in messages)]
        messages += _ground_truth_tf(traj, min(times), max(times))
    for sensor, frame in cameras:
        model = native.cameras.get(sensor)
        if model is not None:
            messages += [Message(calibration_topic(sensor), fm.CAMERA_CALIBRATION,
                                 camera_calibration(f.timestamp_ns, optical_frame(frame), model),
                                 f.timestamp_ns) for f in listing.frames if f.sensor == sensor]
    messages.sort(key=lambda m: (m.log_time_ns, m.topic != topics.TF, m.topic))  # the tree before its users
    listing.messages = messages
    listing.metadata[METADATA] = meta = metadata(native, origin)
    if "dataset" in listing.metadata and traj is not None:  # what the report's map view reads
        listing.metadata["dataset"]["world_frame"] = f"map: {meta['map']}"


ODOMETRY_FRAMES = (topics.ODOM_FRAME, "radar_odom")
"""Frames of a dataset's odometry poses (base_link at the odometry's first row)."""


def _odometry_frames(messages: list[Any], traj: Any) -> list[StaticTransform]:
    """`map -> odom` (and `radar_odom`) where odometry poses are given: the ground truth at the first pose
    it covers times the inverse of the odometry pose then (the identity without ground truth)."""
    from unloc_stream.datasets.base import StaticTransform
    from unloc_stream.mcap import foxglove_msgs as fm

    out = []
    for frame in ODOMETRY_FRAMES:
        poses = [m for m in messages if m.schema == fm.POSE_IN_FRAME and m.payload.frame_id == frame]
        if not poses:
            continue
        t_map_odom = np.eye(4)
        inside = (traj.covers(np.array([m.log_time_ns for m in poses], dtype=np.int64)) if traj is not None
                  else np.zeros(len(poses), dtype=bool))
        if inside.any():
            m = poses[int(np.argmax(inside))]
            pos, quat = traj.vehicle_poses(np.array([m.log_time_ns]))
            o = m.payload.pose
            t_odom_base = geometry.pose_to_matrix(np.array([o.position.x, o.position.y, o.position.z]),
                                                  np.array([o.orientation.x, o.orientation.y,
                                                            o.orientation.z, o.orientation.w]))
            t_map_odom = geometry.pose_to_matrix(pos[0], quat[0]) @ geometry.invert_se3(t_odom_base)
        p, q = _pose(t_map_odom)
        out.append(StaticTransform(topics.WORLD_FRAME, frame, p, q))
    return out


def _is_camera(sensor: str) -> bool:
    from unloc_core.sensors import Modality
    from unloc_stream.rig import default_sensors

    known = default_sensors()
    return sensor in known and known.modality_of(sensor) is Modality.CAMERA


def _ground_truth_tf(traj: Any, t_lo: int, t_hi: int) -> list[Any]:
    """`/tf` map -> base_link at every pose of the trajectory within [t_lo, t_hi] (the file's first and last
    message) and one on each side."""
    from unloc_stream.datasets.base import Message
    from unloc_stream.mcap import foxglove_msgs as fm

    t = traj.times_ns
    lo = max(0, int(np.searchsorted(t, t_lo, side="right")) - 1)
    hi = min(len(t), int(np.searchsorted(t, t_hi, side="left")) + 1)
    times = t[lo:hi]
    pos, quat = traj.vehicle_poses(times)
    return [Message(topics.TF, fm.FRAME_TRANSFORM,
                    fm.frame_transform(int(s), topics.WORLD_FRAME, topics.VEHICLE_FRAME, p, q), int(s))
            for s, p, q in zip(times.tolist(), pos, quat, strict=True)]


def camera_calibration(timestamp_ns: int, frame_id: str, model: CameraModel) -> Any:
    """A foxglove.CameraCalibration of a pinhole model: K, the identity R and P = [K | 0]."""
    from unloc_stream.mcap import foxglove_msgs as fm

    k = [model.fx, 0.0, model.cx, 0.0, model.fy, model.cy, 0.0, 0.0, 1.0]
    p = [model.fx, 0.0, model.cx, 0.0, 0.0, model.fy, model.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return fm.camera_calibration(timestamp_ns, frame_id, model.width, model.height, k, p,
                                 model.distortion_model, list(model.distortion))


def odometry_chain(relative: Iterable[np.ndarray], native: NativeFrames) -> np.ndarray:
    """Relative vehicle motions T_prev_next (native vehicle axes) chained into T_odom_base_link (N+1, 4, 4):
    `odom` is base_link at the first row."""
    t_vb = native.base_in_vehicle()
    t_bv = geometry.invert_se3(t_vb)
    out = [np.eye(4)]
    for rel in relative:
        out.append(out[-1] @ (t_bv @ rel @ t_vb))
    return np.stack(out)


def native_transforms(frames_metadata: dict[str, str]) -> tuple[np.ndarray, np.ndarray]:
    """T_world_map and T_base_link_vehicle of a file's `frames` metadata: a pose T_map_base_link is
    T_world_map · T_map_base_link · T_base_link_vehicle in the dataset's own frames (those of files
    converted before REP-103 frames). ValueError when the metadata does not say."""
    try:
        world, vehicle = frames_metadata["native_world_axes"], frames_metadata["native_vehicle_axes"]
        origin = np.array([float(frames_metadata[f"map_origin_{a}"]) for a in "xyz"])
        t_mw = np.eye(4)
        t_mw[:3, :3] = AXES[world]
        t_vb = NativeFrames(world, vehicle, "").base_in_vehicle()
    except (KeyError, ValueError, TypeError):
        raise ValueError("the frames metadata does not give the dataset's own frames and map origin"
                         ) from None
    t_mw[:3, 3] = -origin
    return geometry.invert_se3(t_mw), geometry.invert_se3(t_vb)


def map_poses_from_native(frames_metadata: dict[str, str], positions: np.ndarray, quats_xyzw: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Vehicle poses in the dataset's own world/vehicle frames (N, 3), (N, 4) as base_link poses in `map`."""
    t_wm, t_bv = native_transforms(frames_metadata)
    mats = geometry.invert_se3(t_wm)[None] @ geometry.pose_to_matrix(positions, quats_xyzw).reshape(-1, 4, 4)
    return geometry.matrix_to_pose(mats @ geometry.invert_se3(t_bv)[None])


def native_poses_from_map(frames_metadata: dict[str, str], positions: np.ndarray, quats_xyzw: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of `map_poses_from_native`: base_link poses in `map` in the dataset's own frames."""
    t_wm, t_bv = native_transforms(frames_metadata)
    mats = t_wm[None] @ geometry.pose_to_matrix(positions, quats_xyzw).reshape(-1, 4, 4) @ t_bv[None]
    return geometry.matrix_to_pose(mats)


@dataclass(frozen=True)
class Geographic:
    """A file's map origin in UTM, so that map positions can be given as latitude and longitude."""

    zone: str
    origin: tuple[float, float, float]

    def lat_lon_alt(self, position: np.ndarray) -> tuple[float, float, float]:
        """WGS84 latitude, longitude (degrees) and height (m) of a map position."""
        x, y, z = (float(v) for v in position)
        lat, lon = utm_to_wgs84(self.origin[0] + x, self.origin[1] + y, self.zone)
        return lat, lon, self.origin[2] + z


def geographic(frames_metadata: dict[str, str] | None) -> Geographic | None:
    """The UTM origin of a file's `frames` metadata; None where the map has no geographic origin."""
    meta = frames_metadata or {}
    zone = meta.get("utm_zone", "")
    try:
        parse_zone(zone)
        origin = tuple(float(meta[f"map_origin_{a}"]) for a in "xyz")
    except (KeyError, ValueError):
        return None
    if not all(math.isfinite(v) for v in origin):
        return None
    return Geographic(zone, origin)  # type: ignore[arg-type]


def frames_metadata_of(path: Any) -> dict[str, str] | None:
    """The `frames` metadata record of an MCAP file; None in files converted before REP-103 frames."""
    from unloc_stream.mcap.reader import McapReader

    with McapReader(path) as reader:
        for record in reader.metadata():
            if record.name == METADATA:
                return dict(record.data)
    return None


def pose_frame(frames_metadata: dict[str, str] | None) -> dict[str, Any]:
    """The frame a file's poses are in, as a checkpoint records it: `map` with its origin and zone, or
    `world` for a file converted before REP-103 frames."""
    if not frames_metadata:
        return {"frame_id": NATIVE_WORLD}
    origin = [float(frames_metadata.get(f"map_origin_{a}", "nan")) for a in "xyz"]
    return {"frame_id": topics.WORLD_FRAME, "map_origin": origin,
            "utm_zone": frames_metadata.get("utm_zone", "")}


def frame_geographic(frame: dict[str, Any]) -> Geographic | None:
    """The UTM origin of a recorded pose frame (`pose_frame`, a checkpoint's `meta.frame`); None where it
    has none."""
    if frame.get("frame_id") != topics.WORLD_FRAME:
        return None
    origin = frame.get("map_origin") or []
    return geographic({"utm_zone": str(frame.get("utm_zone", "")),
                       **{f"map_origin_{a}": str(v) for a, v in zip("xyz", origin, strict=False)}})


def frame_text(frame: dict[str, Any]) -> str:
    """A recorded pose frame in words: `map (origin 600000, 5700000, 0; zone 30U)` or `world`."""
    if frame.get("frame_id") != topics.WORLD_FRAME:
        return str(frame.get("frame_id", "?"))
    origin = ", ".join(f"{v:.0f}" for v in frame.get("map_origin", []))
    zone = f"; zone {frame['utm_zone']}" if frame.get("utm_zone") else ""
    return f"map (origin {origin}{zone})"


class EstimateFrames:
    """What a scored or live file adds to each pose so that its scene hangs together: `/tf`
    `map -> base_link` (truth) and `map -> base_link/<estimate>`, and a LocationFix of each estimate
    where the map has a geographic origin."""

    def __init__(self, frames_metadata: dict[str, str] | None) -> None:
        self.geo = geographic(frames_metadata)

    @staticmethod
    def write_truth(writer: Any, stamp: int, frame_id: str, position: Any, quat: Any) -> None:
        from unloc_stream.mcap import foxglove_msgs as fm

        if frame_id == topics.WORLD_FRAME:
            writer.write(topics.TF, fm.FRAME_TRANSFORM, fm.frame_transform(
                stamp, frame_id, topics.VEHICLE_FRAME, list(position), list(quat)), stamp)

    def write_estimate(self, writer: Any, stamp: int, name: str, frame_id: str, position: Any, quat: Any
                       ) -> None:
        from unloc_stream.mcap import foxglove_msgs as fm

        if frame_id != topics.WORLD_FRAME:  # a file of the world/vehicle frames: nothing to hang it on
            return
        writer.write(topics.TF, fm.FRAME_TRANSFORM, fm.frame_transform(
            stamp, frame_id, topics.estimate_frame(name), list(position), list(quat)), stamp)
        fix = estimate_fix(self.geo, stamp, name, position)
        if fix is not None:
            writer.write(topics.estimate_fix_topic(name), fm.LOCATION_FIX, fix, stamp)


def estimate_fix(geo: Geographic | None, stamp: int, name: str, position: Any) -> Any:
    """The foxglove.LocationFix of an estimate's map position (frame `base_link/<name>`); None without a
    geographic origin."""
    from unloc_stream.mcap import foxglove_msgs as fm

    if geo is None:
        return None
    lat, lon, alt = geo.lat_lon_alt(np.asarray(position, dtype=np.float64))
    return fm.location_fix(stamp, topics.estimate_frame(name), lat, lon, alt)
