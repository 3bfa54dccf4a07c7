"""The project's MCAP messages as ROS 2 messages (rosbags' typestore classes), with the same times: the
bag time or source timestamp is the MCAP log time, the header's stamp the message's own timestamp. Used by
`unloc export ros2` (batch/ros2_export.py) and by the live topics of `--ros2` (live/ros2_live.py).

  foxglove.PointCloud        sensor_msgs/msg/PointCloud2      (fields, stride and bytes unchanged)
  foxglove.RawImage          sensor_msgs/msg/Image
  foxglove.CompressedImage   sensor_msgs/msg/CompressedImage
  foxglove.CameraCalibration sensor_msgs/msg/CameraInfo
  foxglove.LocationFix       sensor_msgs/msg/NavSatFix
  foxglove.FrameTransform    tf2_msgs/msg/TFMessage           (/tf_static: one message of every
                                                               transform, transient-local QoS)
  foxglove.PoseInFrame       nav_msgs/msg/Odometry            (ground truth, INS, odometry)
  unloc.PoseEstimate         geometry_msgs/msg/PoseWithCovarianceStamped (covariance unknown: zeros)
  other json (unloc.Sample, unloc.WorkerStatus)  std_msgs/msg/String, the JSON text

/unloc/pose/<combination> repeats /unloc/estimate/<combination> and is left out. A topic name that ROS 2
does not take (`L1+C1+R`) has each such character replaced by `_`.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from typing import Any

import numpy as np

from unloc_stream.errors import FormatError
from unloc_stream.topics import TF_STATIC

TYPESTORE = "ROS2_JAZZY"
POSE_PREFIX, ESTIMATE_PREFIX = "/unloc/pose/", "/unloc/estimate/"
ROS2_TYPES: dict[str, str] = {
    "foxglove.PointCloud": "sensor_msgs/msg/PointCloud2",
    "foxglove.RawImage": "sensor_msgs/msg/Image",
    "foxglove.CompressedImage": "sensor_msgs/msg/CompressedImage",
    "foxglove.CameraCalibration": "sensor_msgs/msg/CameraInfo",
    "foxglove.LocationFix": "sensor_msgs/msg/NavSatFix",
    "foxglove.FrameTransform": "tf2_msgs/msg/TFMessage",
    "foxglove.PoseInFrame": "nav_msgs/msg/Odometry",
    "unloc.PoseEstimate": "geometry_msgs/msg/PoseWithCovarianceStamped",
}
JSON_TEXT_TYPE = "std_msgs/msg/String"


def ros2_topic(topic: str) -> str:
    """The ROS 2 name of a topic: characters ROS 2 does not take become `_`, as does a token that would
    start with a digit."""
    parts = [re.sub(r"[^A-Za-z0-9_]", "_", p) for p in topic.strip("/").split("/")]
    return "/" + "/".join(f"_{p}" if p[:1].isdigit() else p for p in parts if p)


def _stamp(types: Any, ns: int) -> Any:
    return types["builtin_interfaces/msg/Time"](sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def _header(types: Any, ns: int, frame_id: str) -> Any:
    return types["std_msgs/msg/Header"](stamp=_stamp(types, ns), frame_id=frame_id)


def _pb_ns(stamp: Any) -> int:
    return int(stamp.seconds) * 1_000_000_000 + int(stamp.nanos)


def _pose(types: Any, position: Any, orientation: Any) -> Any:
    return types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](
            x=float(position[0]), y=float(position[1]), z=float(position[2])
        ),
        orientation=types["geometry_msgs/msg/Quaternion"](
            x=float(orientation[0]), y=float(orientation[1]), z=float(orientation[2]), w=float(orientation[3])
        ),
    )


class Ros2Converter:
    """Turns one source message into its ROS 2 message (rosbags' typestore classes): for the export,
    and for the live topics of `unloc replay --ros2`."""

    def __init__(self, typestore: Any, base_frame: str) -> None:
        self.ts = typestore
        self.t = typestore.types
        self.base_frame = base_frame

    @staticmethod
    def parse(schema_name: str, data: bytes, where: str) -> Any:
        """The Foxglove protobuf message of `data`; FormatError naming `where` when it does not parse."""
        from unloc_stream.mcap import foxglove_msgs as fm

        pb = fm.message_class(schema_name)()
        try:
            pb.ParseFromString(data)
        except Exception as exc:
            raise FormatError(f"{where}: invalid {schema_name} protobuf: {exc}") from None
        return pb

    def convert(self, schema_name: str, message_encoding: str, msgtype: str, data: bytes, where: str) -> Any:
        """The ROS 2 message of one source message (see `plan_topics` for `msgtype`)."""
        if message_encoding == "json":
            if msgtype == JSON_TEXT_TYPE:
                return self.text(data, where)
            return self.estimate(_json(data, where), where)
        pb = self.parse(schema_name, data, where)
        build: dict[str, Callable[[Any, str], Any]] = {
            "foxglove.PointCloud": self.point_cloud,
            "foxglove.RawImage": self.raw_image,
            "foxglove.CompressedImage": self.compressed_image,
            "foxglove.CameraCalibration": self.camera_info,
            "foxglove.LocationFix": self.nav_sat_fix,
            "foxglove.FrameTransform": lambda m, _where: self.tf_message([self.transform(m)]),
            "foxglove.PoseInFrame": self.odometry,
        }
        return build[schema_name](pb, where)

    def point_cloud(self, pb: Any, where: str) -> Any:
        from unloc_stream.mcap.decode import point_dtype

        dtype, _ = point_dtype(pb, where)
        stride = pb.point_stride
        if len(pb.data) % stride:
            raise FormatError(
                f"{where}: PointCloud data of {len(pb.data)} bytes is not a multiple of point_stride {stride}"
            )
        data = np.frombuffer(pb.data, dtype=np.uint8)
        p, q = pb.pose.position, pb.pose.orientation
        if (p.x, p.y, p.z) != (0, 0, 0) or (q.x, q.y, q.z) != (0, 0, 0) or q.w not in (0, 1):
            data = self._posed_points(pb, dtype, where)
        # foxglove NumericType (UINT8=1, INT8=2, ...) -> sensor_msgs/PointField datatype (INT8=1, UINT8=2)
        to_ros = {1: 2, 2: 1, 3: 4, 4: 3, 5: 6, 6: 5, 7: 7, 8: 8}
        fields = [
            self.t["sensor_msgs/msg/PointField"](
                name=f.name, offset=f.offset, datatype=to_ros[f.type], count=1
            )
            for f in pb.fields
        ]
        n = len(pb.data) // stride
        return self.t["sensor_msgs/msg/PointCloud2"](
            header=_header(self.t, _pb_ns(pb.timestamp), pb.frame_id),
            height=1,
            width=n,
            fields=fields,
            is_bigendian=False,
            point_step=stride,
            row_step=stride * n,
            data=data,
            is_dense=True,
        )

    @staticmethod
    def _posed_points(pb: Any, dtype: np.dtype, where: str) -> np.ndarray:
        """A cloud whose origin is posed in its frame: x, y, z moved into the frame itself (PointCloud2 has
        no pose)."""
        from scipy.spatial.transform import Rotation

        if not all(n in (dtype.names or ()) for n in "xyz"):
            raise FormatError(f"{where}: a PointCloud with a pose needs x, y, z fields to export")
        pts = np.frombuffer(pb.data, dtype=dtype).copy()
        q = pb.pose.orientation
        xyz = np.stack([pts[c].astype(np.float64) for c in "xyz"], axis=1)
        quat = [q.x, q.y, q.z, q.w] if (q.x, q.y, q.z, q.w) != (0, 0, 0, 0) else [0, 0, 0, 1]  # unset: none
        offset = [pb.pose.position.x, pb.pose.position.y, pb.pose.position.z]
        xyz = Rotation.from_quat(quat).apply(xyz) + offset
        for i, c in enumerate("xyz"):
            pts[c] = xyz[:, i]
        return np.frombuffer(pts.tobytes(), dtype=np.uint8)

    def raw_image(self, pb: Any, where: str) -> Any:
        from unloc_stream.mcap.decode import decode_raw_image

        decode_raw_image(pb, where)  # checks size, step and encoding
        return self.t["sensor_msgs/msg/Image"](
            header=_header(self.t, _pb_ns(pb.timestamp), pb.frame_id),
            height=pb.height,
            width=pb.width,
            encoding=pb.encoding,
            is_bigendian=0,
            step=pb.step,
            data=np.frombuffer(pb.data, dtype=np.uint8),
        )

    def compressed_image(self, pb: Any, where: str) -> Any:
        return self.t["sensor_msgs/msg/CompressedImage"](
            header=_header(self.t, _pb_ns(pb.timestamp), pb.frame_id),
            format=pb.format,
            data=np.frombuffer(pb.data, dtype=np.uint8),
        )

    def camera_info(self, pb: Any, where: str) -> Any:
        if len(pb.K) != 9 or len(pb.R) not in (0, 9) or len(pb.P) != 12:
            raise FormatError(
                f"{where}: CameraCalibration needs 9 K, 9 R and 12 P values "
                f"(has {len(pb.K)}, {len(pb.R)}, {len(pb.P)})"
            )
        roi = self.t["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        )
        r = list(pb.R) if len(pb.R) == 9 else [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]
        return self.t["sensor_msgs/msg/CameraInfo"](
            header=_header(self.t, _pb_ns(pb.timestamp), pb.frame_id),
            height=pb.height,
            width=pb.width,
            distortion_model=pb.distortion_model,
            d=np.array(pb.D, dtype=np.float64),
            k=np.array(pb.K, dtype=np.float64),
            r=np.array(r, dtype=np.float64),
            p=np.array(pb.P, dtype=np.float64),
            binning_x=0,
            binning_y=0,
            roi=roi,
        )

    def nav_sat_fix(self, pb: Any, where: str) -> Any:
        status_cls = self.t["sensor_msgs/msg/NavSatStatus"]
        cov = list(pb.position_covariance) if len(pb.position_covariance) == 9 else [0.0] * 9
        return self.t["sensor_msgs/msg/NavSatFix"](
            header=_header(self.t, _pb_ns(pb.timestamp), pb.frame_id),
            status=status_cls(status=status_cls.STATUS_FIX, service=status_cls.SERVICE_GPS),
            latitude=pb.latitude,
            longitude=pb.longitude,
            altitude=pb.altitude,
            position_covariance=np.array(cov, dtype=np.float64),
            position_covariance_type=int(pb.position_covariance_type) & 0xFF,
        )

    def transform(self, pb: Any) -> Any:
        t, r = pb.translation, pb.rotation
        return self.t["geometry_msgs/msg/TransformStamped"](
            header=_header(self.t, _pb_ns(pb.timestamp), pb.parent_frame_id),
            child_frame_id=pb.child_frame_id,
            transform=self.t["geometry_msgs/msg/Transform"](
                translation=self.t["geometry_msgs/msg/Vector3"](x=t.x, y=t.y, z=t.z),
                rotation=self.t["geometry_msgs/msg/Quaternion"](x=r.x, y=r.y, z=r.z, w=r.w),
            ),
        )

    def tf_message(self, transforms: list[Any]) -> Any:
        return self.t["tf2_msgs/msg/TFMessage"](transforms=transforms)

    def odometry(self, pb: Any, where: str) -> Any:
        p, q = pb.pose.position, pb.pose.orientation
        zero3 = self.t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        return self.t["nav_msgs/msg/Odometry"](
            header=_header(self.t, _pb_ns(pb.timestamp), pb.frame_id),
            child_frame_id=self.base_frame,
            pose=self.t["geometry_msgs/msg/PoseWithCovariance"](
                pose=_pose(self.t, (p.x, p.y, p.z), (q.x, q.y, q.z, q.w)), covariance=np.zeros(36)
            ),
            twist=self.t["geometry_msgs/msg/TwistWithCovariance"](
                twist=self.t["geometry_msgs/msg/Twist"](linear=zero3, angular=zero3), covariance=np.zeros(36)
            ),
        )

    def estimate(self, obj: dict[str, Any], where: str) -> Any:
        try:
            pos, ori = obj["pose"]["position"], obj["pose"]["orientation"]
            position = (pos["x"], pos["y"], pos["z"])
            orientation = (ori["x"], ori["y"], ori["z"], ori["w"])
            stamp, frame = int(obj["timestamp_ns"]), str(obj["frame_id"])
        except (KeyError, TypeError, ValueError):
            raise FormatError(f"{where}: not an unloc.PoseEstimate (pose, timestamp_ns, frame_id)") from None
        return self.t["geometry_msgs/msg/PoseWithCovarianceStamped"](
            header=_header(self.t, stamp, frame),
            pose=self.t["geometry_msgs/msg/PoseWithCovariance"](
                pose=_pose(self.t, position, orientation), covariance=np.zeros(36)
            ),
        )

    def text(self, data: bytes, where: str) -> Any:
        try:
            return self.t[JSON_TEXT_TYPE](data=data.decode("utf-8"))
        except UnicodeDecodeError:
            raise FormatError(f"{where}: a json message that is not UTF-8") from None


def base_frame_of(reader: Any) -> str:
    """The vehicle's frame: the parent most sensors hang from on /tf_static (`base_link` without one)."""
    from unloc_stream.mcap.decode import decode

    parents: dict[str, int] = {}
    children: set[str] = set()
    if TF_STATIC in reader.topics():
        for msg in reader.messages(topics=[TF_STATIC]):
            tf = decode(msg)
            parents[tf.parent_frame_id] = parents.get(tf.parent_frame_id, 0) + 1
            children.add(tf.child_frame_id)
    return max(parents, key=lambda p: (p not in children, parents[p])) if parents else "base_link"


def plan_topics(table: dict[str, Any]) -> tuple[dict[str, str], dict[str, str]]:
    """{source topic: ROS 2 type} of the topics exported and {topic: why} of those left out."""
    plan, left = {}, {}
    for topic, info in sorted(table.items()):
        name = info.schema_name
        if topic.startswith(POSE_PREFIX) and ESTIMATE_PREFIX + topic[len(POSE_PREFIX) :] in table:
            left[topic] = f"the same poses as {ESTIMATE_PREFIX}{topic[len(POSE_PREFIX) :]}"
        elif name in ROS2_TYPES and (name.startswith("foxglove.") == (info.message_encoding == "protobuf")):
            plan[topic] = ROS2_TYPES[name]
        elif info.message_encoding == "json":
            plan[topic] = JSON_TEXT_TYPE
        else:
            left[topic] = f"no ROS 2 type for {name} ({info.message_encoding})"
    return plan, left


def _json(data: bytes, where: str) -> dict[str, Any]:
    try:
        obj = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
        raise FormatError(f"{where}: invalid JSON message") from None
    if not isinstance(obj, dict):
        raise FormatError(f"{where}: a JSON message that is not an object")
    return obj
