"""ROS bags as a source: a ROS 1 `.bag` file or a ROS 2 bag folder (sqlite3 or MCAP storage), read with
rosbags. `--map` names the bag topic of each sensor and of the pose source, for example
`velodyne_left=/points_raw,mono_left=/camera/image_raw,radar=/radar/polar,poses=/odom`; the file then
holds what a raw folder of those sensors gives: the frames under the project's topics, the ground truth
and the samples.

Sensor topics: sensor_msgs/PointCloud2 for a LiDAR (x y z, intensity and ring and time when present);
sensor_msgs/Image or CompressedImage for a camera (a compressed one is decoded to mono8 or bgr8);
CompressedImage (png) or a mono8 Image for the radar. Pose topics: nav_msgs/Odometry,
geometry_msgs/PoseStamped, PoseWithCovarianceStamped or TransformStamped. A frame's time is its header
stamp (the bag's receive time where the stamp is zero). Extrinsics come from /tf_static when it links a
sensor's frame_id to a parent; otherwise the sensor sits at its parent's origin.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from unloc_stream import topics
from unloc_stream.datasets.base import Dataset, Listing, SourceFrame, StaticTransform, in_window, window_ns
from unloc_stream.datasets.decoding import DecodeResult, point_cloud_result
from unloc_stream.errors import ConfigError, FormatError, InputError
from unloc_stream.frames import NATIVE_VEHICLE, NativeFrames, optical_frame
from unloc_stream.mcap import foxglove_msgs as fm

POSE_KEY = "poses"
LIDAR_TYPES = ("sensor_msgs/msg/PointCloud2",)
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
POSE_TYPES = (
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "geometry_msgs/msg/TransformStamped",
)
# sensor_msgs/PointField datatype -> numpy
POINT_FIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def parse_map(text: str | None) -> dict[str, str]:
    """`SENSOR=/topic,...,poses=/topic` -> {sensor (full name) or "poses": topic}; ConfigError if bad."""
    from unloc_stream.rig import default_sensors

    if not text:
        raise ConfigError(
            "--map: a bag needs its topics named: --map SENSOR=/topic,...[,poses=/topic] "
            "(`unloc info` of a bag does not apply; `rosbags` or `ros2 bag info` lists them)"
        )
    out: dict[str, str] = {}
    for item in (s.strip() for s in text.split(",") if s.strip()):
        name, sep, topic = item.partition("=")
        name, topic = name.strip(), topic.strip()
        if not sep or not topic.startswith("/"):
            raise ConfigError(f"--map {item!r}: expected SENSOR=/topic (or poses=/topic)")
        if name != POSE_KEY:
            try:
                name = default_sensors().resolve(name)
            except ValueError as exc:
                raise ConfigError(f"--map {item!r}: {exc}") from None
        if name in out:
            raise ConfigError(f"--map: {name} is given twice")
        out[name] = topic
    if not [k for k in out if k != POSE_KEY]:
        raise ConfigError("--map: names no sensor topic")
    return out


def _open(path: str) -> Any:
    """An open AnyReader of a bag, kept for the frames that follow (the decoder reads one at a time)."""
    try:
        st = Path(path).stat()
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror}") from None
    return _open_version(path, st.st_mtime_ns, st.st_size)


@lru_cache(maxsize=2)
def _open_version(path: str, _mtime_ns: int, _size: int) -> Any:
    from rosbags.highlevel import AnyReader

    reader = AnyReader([Path(path)])
    try:
        reader.open()
    except Exception as exc:  # rosbags raises its own errors for files that are no bags
        raise FormatError(
            f"{path}: not a readable ROS bag: {str(exc).splitlines()[0] if str(exc) else exc}"
        ) from None
    return reader


def _stamp_ns(msg: Any, bag_time: int) -> int:
    stamp = msg.header.stamp
    ns = int(stamp.sec) * 1_000_000_000 + int(getattr(stamp, "nanosec", getattr(stamp, "nsec", 0)))
    return ns if ns > 0 else int(bag_time)


def _pose_matrix(msg: Any, msgtype: str) -> np.ndarray:
    from unloc_core import geometry

    if msgtype == "geometry_msgs/msg/TransformStamped":
        t, q = msg.transform.translation, msg.transform.rotation
    else:
        pose = msg.pose.pose if msgtype in (POSE_TYPES[0], POSE_TYPES[2]) else msg.pose
        t, q = pose.position, pose.orientation
    return geometry.pose_to_matrix(np.array([t.x, t.y, t.z]), np.array([q.x, q.y, q.z, q.w]))


@dataclass(frozen=True)
class RosbagSettings:
    """A bag's own conversion settings: which bag topic is which sensor, and where the poses are."""

    map: str | None = None
    """`SENSOR=/topic,...[,poses=/topic]` (sensors by name or L1 L2 C1 C2 C3 R); a bag needs it."""

    def __post_init__(self) -> None:
        if self.map is not None:
            parse_map(self.map)

    def topics(self) -> dict[str, str]:
        """{sensor (full name) or "poses": bag topic}; ConfigError without --map."""
        return parse_map(self.map)


class RosbagDataset(Dataset):
    """One ROS 1 bag file or ROS 2 bag folder, its topics mapped to sensors by --map."""

    name = "rosbag"
    settings_type = RosbagSettings
    layout = "a ROS 1 .bag file or a ROS 2 bag folder (metadata.yaml with .db3 or .mcap files)"
    decode_in_workers = False  # each frame is read from the bag by the one process that has it open

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """--map: which bag topic is which sensor, and where the poses are."""
        group = parser.add_argument_group("rosbag")
        group.add_argument(
            "--map",
            default=argparse.SUPPRESS,
            metavar="SPEC",
            help="rosbag: SENSOR=/topic,... and poses=/topic (sensors by name or L1 L2 C1 C2 C3 R), "
            "e.g. velodyne_left=/points_raw,mono_left=/camera/image_raw,poses=/odom",
        )

    def list(self) -> Listing:
        """Every message of the mapped sensor topics as a frame; the pose topic as the ground truth."""
        from unloc_core.sensors import Modality
        from unloc_stream.datasets.groundtruth import Trajectory
        from unloc_stream.rig import default_sensors

        spec = self.settings.topics()
        if self.options.sensors is not None:
            wanted = set(default_sensors().resolve_many(",".join(self.options.sensors)))
            unknown = wanted - set(spec)
            if unknown:
                raise ConfigError(f"--sensors: {', '.join(sorted(unknown))} not in --map")
            spec = {k: v for k, v in spec.items() if k == POSE_KEY or k in wanted}
        if not self.root.exists():
            raise InputError(f"{self.root}: not found (expected {self.layout})")
        reader = _open(str(self.source))
        by_topic = {c.topic: c for c in reader.connections}
        for key, topic in spec.items():
            conn = by_topic.get(topic)
            if conn is None:
                raise ConfigError(
                    f"{self.root}: --map {key}={topic}: no such topic in the bag (it has "
                    f"{', '.join(sorted(by_topic)) or 'none'})"
                )
            allowed = (
                POSE_TYPES
                if key == POSE_KEY
                else LIDAR_TYPES
                if default_sensors().modality_of(key) is Modality.LIDAR
                else IMAGE_TYPES
            )
            if conn.msgtype not in allowed:
                raise ConfigError(
                    f"{self.root}: --map {key}={topic}: {conn.msgtype} is not a {key} type "
                    f"(takes {', '.join(allowed)})"
                )
        storage = self._storage_file()
        sensors = {topic: key for key, topic in spec.items() if key != POSE_KEY}
        rows: list[tuple[int, str, int, int, str]] = []  # stamp, sensor, bag time, its index there, ros frame
        ordinal: dict[tuple[str, int], int] = {}
        poses: list[tuple[int, np.ndarray]] = []
        conns = [by_topic[t] for t in spec.values()]
        for conn, bag_time, raw in reader.messages(connections=conns):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as exc:
                raise FormatError(
                    f"{self.root}: {conn.topic} at bag time {bag_time}: cannot deserialize "
                    f"{conn.msgtype}: {type(exc).__name__}"
                ) from None
            if conn.topic in sensors:
                k = ordinal.get((conn.topic, bag_time), 0)  # messages of one topic at one bag time
                ordinal[(conn.topic, bag_time)] = k + 1
                rows.append((_stamp_ns(msg, bag_time), sensors[conn.topic], bag_time, k, msg.header.frame_id))
            else:
                poses.append((_stamp_ns(msg, bag_time), _pose_matrix(msg, conn.msgtype)))
        if not rows:
            raise FormatError(f"{self.root}: no message on the mapped sensor topics")
        rows.sort()
        lo, hi = window_ns(self.options, rows[0][0])
        frames = [
            SourceFrame(
                sensor,
                topics.sensor_topic(sensor),
                stamp,
                storage,
                f"{__name__}:decode_bag_frame",
                sensor,
                (("bag", str(self.source)), ("topic", spec[sensor]), ("bag_time", bag_time), ("ordinal", k)),
            )
            for stamp, sensor, bag_time, k, _ in rows
            if in_window(stamp, lo, hi)
        ]
        if not frames:
            raise FormatError(f"{self.root}: no frame inside the --start/--duration window")
        trajectory = None
        if poses:
            poses.sort(key=lambda p: p[0])
            times = np.array([t for t, _ in poses], dtype=np.int64)
            keep = np.concatenate([[True], np.diff(times) > 0])  # one pose per time
            try:
                trajectory = Trajectory.from_matrices(
                    times[keep], np.array([m for _, m in poses])[keep], "poses"
                )
            except ValueError as exc:
                raise FormatError(f"{self.root}: {spec[POSE_KEY]}: {exc}") from None
        listing = Listing(frames=frames, trajectory=trajectory)
        ros_frames = {sensor: frame_id for _, sensor, _, _, frame_id in rows}
        listing.transforms = self._extrinsics(reader, by_topic, ros_frames)
        listing.native = NativeFrames("enu", "flu", f"the frame of {spec.get(POSE_KEY, 'the poses')}",
                                      local=True, camera_axes="optical")
        listing.metadata["dataset"] = {
            "name": "rosbag",
            "source": self.source.name,
            "topics": ",".join(f"{k}={v}" for k, v in spec.items()),
            "time": "header stamps (the bag time where a stamp is zero)",
            "vehicle_frame": f"the child frame of {spec[POSE_KEY]}"
            if POSE_KEY in spec
            else "none (no poses)",
        }
        return listing

    def _storage_file(self) -> str:
        """The file the frames are read from (a ROS 2 folder's first storage file)."""
        if self.source.is_dir():
            files = sorted(p for p in self.source.iterdir() if p.suffix in (".mcap", ".db3") and p.is_file())
            if not files:
                raise FormatError(f"{self.root}: a ROS 2 bag folder without .mcap or .db3 files")
            return str(files[0])
        return str(self.source)

    @staticmethod
    def _extrinsics(
        reader: Any, by_topic: dict[str, Any], ros_frames: dict[str, str]
    ) -> list[StaticTransform]:
        """Each sensor's pose in its parent from /tf_static (the parent named as in the bag), else at the
        vehicle frame's origin; and a sensor's `<frame>_optical` under it where the bag has one (a bag
        written by `unloc export ros2`), which then replaces the optical frame taken as the sensor's own."""
        found: dict[str, StaticTransform] = {}
        optical: list[StaticTransform] = []
        conn = by_topic.get("/tf_static")
        if conn is not None:
            child_of = {frame_id: sensor for sensor, frame_id in ros_frames.items()}
            for c, _t, raw in reader.messages(connections=[conn]):
                for tf in reader.deserialize(raw, c.msgtype).transforms:
                    t, q = tf.transform.translation, tf.transform.rotation
                    sensor = child_of.get(tf.child_frame_id)
                    if sensor is not None:
                        found[sensor] = StaticTransform(
                            tf.header.frame_id, sensor, (t.x, t.y, t.z), (q.x, q.y, q.z, q.w)
                        )
                    sensor = child_of.get(tf.header.frame_id)
                    if sensor is not None and tf.child_frame_id == optical_frame(tf.header.frame_id):
                        optical.append(StaticTransform(sensor, optical_frame(sensor), (t.x, t.y, t.z),
                                                       (q.x, q.y, q.z, q.w)))
        return [
            found.get(s, StaticTransform(NATIVE_VEHICLE, s, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)))
            for s in sorted(ros_frames)
        ] + optical


def decode_bag_frame(frame: SourceFrame) -> DecodeResult:
    """One sensor message of the bag as the project's message for that sensor."""
    from unloc_core.sensors import Modality
    from unloc_stream.rig import default_sensors

    radar = default_sensors().modality_of(frame.sensor) is Modality.RADAR
    params = dict(frame.params)
    reader = _open(params["bag"])
    conns = [c for c in reader.connections if c.topic == params["topic"]]
    t = int(params["bag_time"])
    same_time = [(c, raw) for c, _t, raw in reader.messages(connections=conns, start=t, stop=t + 1)]
    pick = int(params["ordinal"])
    if not 0 <= pick < len(same_time):
        raise FormatError(f"{params['bag']}: {params['topic']} at bag time {t}: the message is gone")
    conn, raw = same_time[pick]
    where = f"{params['bag']}: {params['topic']} at bag time {t}"
    try:
        msg = reader.deserialize(raw, conn.msgtype)
    except Exception as exc:
        raise FormatError(f"{where}: cannot deserialize {conn.msgtype}: {type(exc).__name__}") from None
    if conn.msgtype == "sensor_msgs/msg/PointCloud2":
        return point_cloud_result(frame, cloud_points(msg, where), len(raw))
    out = DecodeResult(len(raw))
    if conn.msgtype == "sensor_msgs/msg/CompressedImage":
        data = bytes(msg.data)
        if radar:
            out.add(
                frame.topic,
                fm.COMPRESSED_IMAGE,
                fm.compressed_image(
                    data, str(msg.format).split(";")[0].strip() or "png", frame.timestamp_ns, frame.frame_id
                ),
                frame.timestamp_ns,
            )
            return out
        image, encoding = _decompress(data, where)
    else:
        image, encoding = image_array(msg, where)
        if radar:
            import cv2

            ok, png = cv2.imencode(".png", image)
            if not ok or encoding not in ("mono8", "8UC1"):
                raise FormatError(f"{where}: a radar Image must be mono8 (the polar scan), not {encoding}")
            out.add(
                frame.topic,
                fm.COMPRESSED_IMAGE,
                fm.compressed_image(png.tobytes(), "png", frame.timestamp_ns, frame.frame_id),
                frame.timestamp_ns,
            )
            return out
    out.add(
        frame.topic,
        fm.RAW_IMAGE,
        fm.raw_image(image, encoding, frame.timestamp_ns, frame.frame_id),
        frame.timestamp_ns,
    )
    return out


def cloud_points(msg: Any, where: str) -> np.ndarray:
    """PointCloud2 -> the project's point array: x y z, intensity (0 where absent), ring and time if there."""
    from unloc_stream.datasets.velodyne import POINT_DTYPE, XYZI_DTYPE

    n = int(msg.width) * int(msg.height)
    step = int(msg.point_step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if (
        step <= 0
        or int(msg.row_step) < int(msg.width) * step
        or len(data) < int(msg.row_step) * int(msg.height)
    ):
        raise FormatError(
            f"{where}: PointCloud2 of {msg.width} x {msg.height} points, point_step {step} and "
            f"row_step {msg.row_step} needs more than its {len(data)} bytes"
        )
    order = ">" if msg.is_bigendian else "<"
    fields = {}
    for f in msg.fields:
        code = POINT_FIELD_DTYPES.get(int(f.datatype))
        if code is None or int(f.offset) + np.dtype(code).itemsize > step:
            raise FormatError(
                f"{where}: PointCloud2 field {f.name!r} (datatype {f.datatype}, offset {f.offset}) "
                f"does not fit point_step {step}"
            )
        fields[f.name] = (np.dtype(order + code if np.dtype(code).itemsize > 1 else code), int(f.offset))
    if not all(c in fields for c in "xyz"):
        raise FormatError(f"{where}: PointCloud2 without x, y and z fields (has {', '.join(fields)})")
    rows = data[: int(msg.row_step) * int(msg.height)].reshape(int(msg.height), int(msg.row_step))
    packed = np.ascontiguousarray(rows[:, : int(msg.width) * step]).reshape(n, step)
    view = np.ndarray(
        n,
        dtype=np.dtype(
            {
                "names": list(fields),
                "formats": [v[0] for v in fields.values()],
                "offsets": [v[1] for v in fields.values()],
                "itemsize": step,
            }
        ),
        buffer=packed,
    )
    intensity = next((k for k in ("intensity", "i", "reflectance") if k in fields), None)
    has_ring_time = "ring" in fields and ("time" in fields or "t" in fields)
    out = np.empty(n, dtype=POINT_DTYPE if has_ring_time else XYZI_DTYPE)
    for c in "xyz":
        out[c] = view[c]
    out["intensity"] = view[intensity] if intensity else 0.0
    if has_ring_time:
        out["ring"] = view["ring"]
        out["time"] = view["time" if "time" in fields else "t"]
    return out


def image_array(msg: Any, where: str) -> tuple[np.ndarray, str]:
    """sensor_msgs/Image -> (array with the row step removed, encoding)."""
    from unloc_stream.limits import check_image

    encoding = str(msg.encoding)
    if encoding not in fm.IMAGE_ENCODINGS:
        raise FormatError(f"{where}: Image encoding {encoding!r} is not supported")
    check_image(int(msg.width), int(msg.height), where)
    channels, code = fm.IMAGE_ENCODINGS[encoding]
    dtype = (
        np.dtype(code).newbyteorder(">" if msg.is_bigendian else "<")
        if np.dtype(code).itemsize > 1
        else (np.dtype(code))
    )
    row = int(msg.width) * channels * dtype.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if int(msg.step) < row or len(data) < int(msg.step) * int(msg.height):
        raise FormatError(
            f"{where}: Image {msg.width}x{msg.height} {encoding} with step {msg.step} needs "
            f"{int(msg.step) * int(msg.height)} bytes, has {len(data)}"
        )
    rows = data[: int(msg.step) * int(msg.height)].reshape(int(msg.height), int(msg.step))[:, :row]
    shape = (int(msg.height), int(msg.width)) + ((channels,) if channels > 1 else ())
    image = np.ascontiguousarray(rows).view(dtype).reshape(shape).astype(dtype.newbyteorder("="), copy=False)
    return image, encoding


def _decompress(data: bytes, where: str) -> tuple[np.ndarray, str]:
    import cv2

    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise FormatError(f"{where}: CompressedImage that OpenCV cannot decode")
    if image.ndim == 2 and image.dtype == np.uint8:
        return image, "mono8"
    if image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8:
        return image, "bgr8"
    raise FormatError(f"{where}: CompressedImage of {image.shape} {image.dtype}: only 8-bit grey or colour")


DATASET = RosbagDataset
