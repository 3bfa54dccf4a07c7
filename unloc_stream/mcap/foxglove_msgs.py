"""Build Foxglove protobuf messages from numpy values; the schema bytes (FileDescriptorSet) MCAP registers."""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from functools import cache
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.descriptor import Descriptor, FileDescriptor
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from google.protobuf.message import Message

from unloc_stream.errors import FormatError

SCHEMA_ENCODING = "protobuf"
MESSAGE_ENCODING = "protobuf"

POINT_CLOUD = "foxglove.PointCloud"
RAW_IMAGE = "foxglove.RawImage"
COMPRESSED_IMAGE = "foxglove.CompressedImage"
POSE_IN_FRAME = "foxglove.PoseInFrame"
FRAME_TRANSFORM = "foxglove.FrameTransform"
LOCATION_FIX = "foxglove.LocationFix"
CAMERA_CALIBRATION = "foxglove.CameraCalibration"

_T = PackedElementField.NumericType
# PackedElementField numeric type <-> little-endian numpy type string.
NUMERIC_TO_DTYPE: dict[int, str] = {
    _T.UINT8: "u1",
    _T.INT8: "i1",
    _T.UINT16: "<u2",
    _T.INT16: "<i2",
    _T.UINT32: "<u4",
    _T.INT32: "<i4",
    _T.FLOAT32: "<f4",
    _T.FLOAT64: "<f8",
}
DTYPE_TO_NUMERIC: dict[str, int] = {np.dtype(v).str: k for k, v in NUMERIC_TO_DTYPE.items()}

# RawImage encoding -> (channels, numpy dtype of one channel value).
IMAGE_ENCODINGS: dict[str, tuple[int, str]] = {
    "mono8": (1, "u1"),
    "8UC1": (1, "u1"),
    "mono16": (1, "<u2"),
    "16UC1": (1, "<u2"),
    "32FC1": (1, "<f4"),
    "rgb8": (3, "u1"),
    "bgr8": (3, "u1"),
    "8UC3": (3, "u1"),
    "rgba8": (4, "u1"),
    "bgra8": (4, "u1"),
    "bayer_rggb8": (1, "u1"),
    "bayer_bggr8": (1, "u1"),
    "bayer_gbrg8": (1, "u1"),
    "bayer_grbg8": (1, "u1"),
    "bayer_rggb16": (1, "<u2"),
    "bayer_bggr16": (1, "<u2"),
    "bayer_gbrg16": (1, "<u2"),
    "bayer_grbg16": (1, "<u2"),
    "uyvy": (2, "u1"),
    "yuyv": (2, "u1"),
    "yuv422": (2, "u1"),
    "yuv422_yuy2": (2, "u1"),
}

MESSAGE_CLASSES: dict[str, type[Message]] = {
    POINT_CLOUD: PointCloud,
    RAW_IMAGE: RawImage,
    COMPRESSED_IMAGE: CompressedImage,
    POSE_IN_FRAME: PoseInFrame,
    FRAME_TRANSFORM: FrameTransform,
    LOCATION_FIX: LocationFix,
    CAMERA_CALIBRATION: CameraCalibration,
}


def message_class(schema_name: str) -> type[Message]:
    """The foxglove_schemas_protobuf class of a schema name such as `foxglove.PointCloud`."""
    cls = MESSAGE_CLASSES.get(schema_name)
    if cls is not None:
        return cls
    package, _, short = schema_name.rpartition(".")
    if package != "foxglove" or not short.isidentifier():
        raise FormatError(f"{schema_name!r} is not a Foxglove protobuf schema")
    try:
        module = importlib.import_module(f"foxglove_schemas_protobuf.{short}_pb2")
    except ModuleNotFoundError:
        raise FormatError(f"{schema_name!r} is not a Foxglove protobuf schema") from None
    cls = getattr(module, short)
    MESSAGE_CLASSES[schema_name] = cls
    return cls


def _file_descriptor_set(descriptor: Descriptor) -> FileDescriptorSet:
    """The file of `descriptor` and all files it imports, dependencies first."""
    fds = FileDescriptorSet()
    done: set[str] = set()

    def add(file: FileDescriptor) -> None:
        if file.name in done:
            return
        done.add(file.name)
        for dep in file.dependencies:
            add(dep)
        file.CopyToProto(fds.file.add())

    add(descriptor.file)
    return fds


@cache
def schema_data(schema_name: str) -> bytes:
    """Serialized FileDescriptorSet of a Foxglove schema: the MCAP schema data for encoding `protobuf`."""
    return _file_descriptor_set(message_class(schema_name).DESCRIPTOR).SerializeToString()


def _stamp(msg: Any, timestamp_ns: int) -> None:
    ns = int(timestamp_ns)
    if ns < 0:
        raise FormatError(f"negative timestamp {ns} ns")
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(ns, 1_000_000_000)


def point_cloud(
    points: np.ndarray,
    timestamp_ns: int,
    frame_id: str,
    position: Sequence[float] = (0.0, 0.0, 0.0),
    quat_xyzw: Sequence[float] = (0.0, 0.0, 0.0, 1.0),
) -> PointCloud:
    """A PointCloud whose fields are the structured array's fields (little-endian), one point per row."""
    msg, data = point_cloud_split(points, timestamp_ns, frame_id, position, quat_xyzw)
    msg.data = data.tobytes()
    return msg


def point_cloud_split(
    points: np.ndarray,
    timestamp_ns: int,
    frame_id: str,
    position: Sequence[float] = (0.0, 0.0, 0.0),
    quat_xyzw: Sequence[float] = (0.0, 0.0, 0.0, 1.0),
) -> tuple[PointCloud, np.ndarray]:
    """`point_cloud` with `data` left empty, and the contiguous array whose bytes belong there."""
    if points.dtype.names is None or points.ndim != 1:
        raise FormatError(
            f"point_cloud needs a 1-D structured array, got shape {points.shape} dtype {points.dtype}"
        )
    msg = PointCloud(frame_id=frame_id, point_stride=points.dtype.itemsize)
    _stamp(msg, timestamp_ns)
    little = []
    for name in points.dtype.names:
        ftype, offset = points.dtype.fields[name][:2]
        if ftype.shape or ftype.kind not in "uif":
            raise FormatError(f"point_cloud: field {name!r} has type {ftype}, not a scalar number")
        ftype = ftype.newbyteorder("<") if ftype.byteorder == ">" else ftype
        numeric = DTYPE_TO_NUMERIC.get(ftype.str)
        if numeric is None:
            raise FormatError(f"point_cloud: field {name!r} has type {ftype}, which PointCloud cannot hold")
        msg.fields.add(name=name, offset=offset, type=numeric)
        little.append((name, ftype, offset))
    target = np.dtype(
        {
            "names": [n for n, _, _ in little],
            "formats": [t for _, t, _ in little],
            "offsets": [o for _, _, o in little],
            "itemsize": points.dtype.itemsize,
        }
    )
    data = np.ascontiguousarray(points if points.dtype == target else points.astype(target))
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in position)
    q = msg.pose.orientation
    q.x, q.y, q.z, q.w = (float(v) for v in quat_xyzw)
    return msg, data


def raw_image(image: np.ndarray, encoding: str, timestamp_ns: int, frame_id: str) -> RawImage:
    """A RawImage of an (H, W) or (H, W, C) array whose channels and type match `encoding`."""
    msg, data = raw_image_split(image, encoding, timestamp_ns, frame_id)
    msg.data = data.tobytes()
    return msg


def raw_image_split(
    image: np.ndarray, encoding: str, timestamp_ns: int, frame_id: str
) -> tuple[RawImage, np.ndarray]:
    """`raw_image` with `data` left empty, and the contiguous array whose bytes belong there."""
    if encoding not in IMAGE_ENCODINGS:
        raise FormatError(f"raw_image: unknown encoding {encoding!r} (known: {', '.join(IMAGE_ENCODINGS)})")
    channels, vtype = IMAGE_ENCODINGS[encoding]
    have = 1 if image.ndim == 2 else (image.shape[2] if image.ndim == 3 else -1)
    if have != channels or np.dtype(vtype).newbyteorder("=") != image.dtype.newbyteorder("="):
        raise FormatError(
            f"raw_image: {encoding} needs {channels} channel(s) of {np.dtype(vtype)}, "
            f"got shape {image.shape} dtype {image.dtype}"
        )
    height, width = image.shape[:2]
    data = np.ascontiguousarray(image, dtype=np.dtype(vtype))
    msg = RawImage(
        frame_id=frame_id,
        width=width,
        height=height,
        encoding=encoding,
        step=width * channels * data.dtype.itemsize,
    )
    _stamp(msg, timestamp_ns)
    return msg, data


def compressed_image(data: bytes, fmt: str, timestamp_ns: int, frame_id: str) -> CompressedImage:
    """A CompressedImage holding `data` unchanged; `fmt` is `png`, `jpeg` or `webp`."""
    msg = CompressedImage(frame_id=frame_id, data=bytes(data), format=fmt)
    _stamp(msg, timestamp_ns)
    return msg


def pose_in_frame(
    timestamp_ns: int, frame_id: str, position: Sequence[float], quat_xyzw: Sequence[float]
) -> PoseInFrame:
    """A PoseInFrame: the pose (position, quaternion x y z w) of something in `frame_id`."""
    msg = PoseInFrame(frame_id=frame_id)
    _stamp(msg, timestamp_ns)
    p, q = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z = (float(v) for v in position)
    q.x, q.y, q.z, q.w = (float(v) for v in quat_xyzw)
    return msg


def frame_transform(
    timestamp_ns: int,
    parent_frame_id: str,
    child_frame_id: str,
    translation: Sequence[float],
    quat_xyzw: Sequence[float],
) -> FrameTransform:
    """A FrameTransform: the pose of `child_frame_id` in `parent_frame_id`."""
    msg = FrameTransform(parent_frame_id=parent_frame_id, child_frame_id=child_frame_id)
    _stamp(msg, timestamp_ns)
    t, q = msg.translation, msg.rotation
    t.x, t.y, t.z = (float(v) for v in translation)
    q.x, q.y, q.z, q.w = (float(v) for v in quat_xyzw)
    return msg


def location_fix(
    timestamp_ns: int,
    frame_id: str,
    latitude: float,
    longitude: float,
    altitude: float,
    covariance: Sequence[float] | None = None,
    covariance_type: int = LocationFix.PositionCovarianceType.UNKNOWN,
) -> LocationFix:
    """A LocationFix in WGS84 degrees and metres; `covariance` is the 3x3 ENU covariance, row-major."""
    msg = LocationFix(
        frame_id=frame_id,
        latitude=float(latitude),
        longitude=float(longitude),
        altitude=float(altitude),
        position_covariance_type=covariance_type,
    )
    _stamp(msg, timestamp_ns)
    if covariance is not None:
        cov = [float(v) for v in np.asarray(covariance, dtype=np.float64).ravel()]
        if len(cov) != 9:
            raise FormatError(f"location_fix: covariance needs 9 values, got {len(cov)}")
        msg.position_covariance.extend(cov)
    return msg


def camera_calibration(
    timestamp_ns: int,
    frame_id: str,
    width: int,
    height: int,
    k: Sequence[float],
    p: Sequence[float],
    distortion_model: str = "",
    d: Sequence[float] = (),
) -> CameraCalibration:
    """A CameraCalibration: intrinsics K (3x3) and projection P (3x4), row-major, R the identity."""
    msg = CameraCalibration(frame_id=frame_id, width=int(width), height=int(height),
                            distortion_model=distortion_model)
    _stamp(msg, timestamp_ns)
    msg.K.extend(float(v) for v in k)
    msg.P.extend(float(v) for v in p)
    msg.R.extend([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])
    msg.D.extend(float(v) for v in d)
    return msg


def serialized_parts(msg: Message, data: Any) -> tuple[bytes, memoryview, bytes]:
    """The serialization of `msg` with its bytes field `data` set to `data`, in three parts whose
    concatenation it is: the bytes before the field's value, the value itself (a view of `data`, not
    copied) and the bytes after.

    The parts are `msg`'s fields numbered below `data`'s, then `data`'s key and length, then those
    numbered above: the protobuf encoder writes fields in number order, so the bytes are exactly those
    of the whole message (tested), at the cost of three small serializations instead of two megabyte
    copies (into the message and out of it).
    """
    if isinstance(data, np.ndarray):  # any dtype, structured included: its bytes in memory order
        view = memoryview(np.ascontiguousarray(data).reshape(-1).view(np.uint8))
    else:
        view = memoryview(data).cast("B")
    head, tail = serialized_around(msg, view.nbytes)
    return head, view, tail


def serialized_around(msg: Message, nbytes: int) -> tuple[bytes, bytes]:
    """The bytes before and after the value of `msg`'s `data` field once it holds `nbytes` bytes
    (`serialized_parts` without the value: for a caller that puts the value in place itself)."""
    field = msg.DESCRIPTOR.fields_by_name["data"]
    if msg.data:
        raise FormatError(f"serialized_parts: {msg.DESCRIPTOR.full_name}.data is already set")
    head, tail = type(msg)(), type(msg)()
    head.CopyFrom(msg)
    tail.CopyFrom(msg)
    for f, _ in msg.ListFields():
        (tail if f.number < field.number else head).ClearField(f.name)
    key = _varint(field.number << 3 | 2) + _varint(nbytes) if nbytes else b""
    return head.SerializeToString() + key, tail.SerializeToString()


def _varint(value: int) -> bytes:
    out = bytearray()
    while value > 0x7F:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)
