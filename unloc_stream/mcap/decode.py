"""decode(): an MCAP message's bytes -> numpy-friendly values (Foxglove protobuf classes; JSON -> dict)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from itertools import pairwise
from typing import Any, Protocol

import numpy as np
from google.protobuf.message import DecodeError

from unloc_stream.errors import FormatError
from unloc_stream.mcap import foxglove_msgs as fm


class _Message(Protocol):
    topic: str
    schema_name: str
    message_encoding: str
    log_time_ns: int
    data: bytes


@dataclass(frozen=True, slots=True)
class PointCloudMsg:
    """A point cloud: `points` is a structured array named after the PointCloud fields (read-only view)."""

    timestamp_ns: int
    frame_id: str
    points: np.ndarray
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    orientation: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))


@dataclass(frozen=True, slots=True)
class RawImageMsg:
    """An uncompressed image: (H, W) or (H, W, C) array viewing the data with its row step."""

    timestamp_ns: int
    frame_id: str
    image: np.ndarray
    encoding: str


@dataclass(frozen=True, slots=True)
class CompressedImageMsg:
    """A compressed image: the bytes unchanged and their format (png, jpeg, ...)."""

    timestamp_ns: int
    frame_id: str
    data: bytes
    format: str


@dataclass(frozen=True, slots=True)
class PoseMsg:
    """A pose in a frame: position (3,) float64 and orientation (4,) quaternion x y z w."""

    timestamp_ns: int
    frame_id: str
    position: np.ndarray
    orientation: np.ndarray


@dataclass(frozen=True, slots=True)
class FrameTransformMsg:
    """The pose of `child_frame_id` in `parent_frame_id`: translation (3,), rotation (4,) x y z w."""

    timestamp_ns: int
    parent_frame_id: str
    child_frame_id: str
    translation: np.ndarray
    rotation: np.ndarray


@dataclass(frozen=True, slots=True)
class LocationFixMsg:
    """A GNSS fix in WGS84 degrees and metres; `position_covariance` is 3x3 (ENU, m^2)."""

    timestamp_ns: int
    frame_id: str
    latitude: float
    longitude: float
    altitude: float
    position_covariance: np.ndarray
    position_covariance_type: int


def _ns(stamp: Any) -> int:
    return stamp.seconds * 1_000_000_000 + stamp.nanos


def _vec(v: Any) -> np.ndarray:
    return np.array([v.x, v.y, v.z], dtype=np.float64)


def _quat(q: Any) -> np.ndarray:
    return np.array([q.x, q.y, q.z, q.w], dtype=np.float64)


def point_dtype(pc: Any, where: str) -> tuple[np.dtype, bool]:
    """The structured dtype of a PointCloud's fields (itemsize = point_stride) and whether it is packed."""
    stride = pc.point_stride
    names, formats, offsets = [], [], []
    for f in pc.fields:
        code = fm.NUMERIC_TO_DTYPE.get(f.type)
        if code is None:
            raise FormatError(f"{where}: PointCloud field {f.name!r} has unknown numeric type {f.type}")
        size = np.dtype(code).itemsize
        if f.offset + size > stride:
            raise FormatError(
                f"{where}: PointCloud field {f.name!r} at offset {f.offset} (+{size}) "
                f"exceeds point_stride {stride}"
            )
        names.append(f.name)
        formats.append(code)
        offsets.append(f.offset)
    if stride <= 0 or not names:
        raise FormatError(f"{where}: PointCloud has point_stride {stride} and {len(names)} fields")
    if len(set(names)) != len(names):
        raise FormatError(f"{where}: PointCloud has repeated field names {names}")
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": stride})
    spans = sorted((o, o + np.dtype(c).itemsize) for o, c in zip(offsets, formats, strict=True))
    tiled = spans[0][0] == 0 and spans[-1][1] == stride and all(a[1] == b[0] for a, b in pairwise(spans))
    return dtype, tiled


def decode_point_cloud(pc: Any, where: str) -> PointCloudMsg:
    """PointCloud -> PointCloudMsg; zero copy when the fields tile the stride, else a gather (packed copy)."""
    dtype, packed = point_dtype(pc, where)
    data = pc.data
    if len(data) % pc.point_stride:
        raise FormatError(
            f"{where}: PointCloud data of {len(data)} bytes is not a multiple of "
            f"point_stride {pc.point_stride}"
        )
    view = np.frombuffer(data, dtype=dtype)
    if not packed:
        dense = np.dtype([(name, dtype.fields[name][0]) for name in dtype.names])
        out = np.empty(view.shape[0], dtype=dense)
        for name in dtype.names:
            out[name] = view[name]
        view = out
    return PointCloudMsg(
        _ns(pc.timestamp), pc.frame_id, view, _vec(pc.pose.position), _quat(pc.pose.orientation)
    )


def decode_raw_image(img: Any, where: str) -> RawImageMsg:
    """RawImage -> RawImageMsg viewing the bytes with the image's step (no copy)."""
    if img.encoding not in fm.IMAGE_ENCODINGS:
        raise FormatError(f"{where}: RawImage encoding {img.encoding!r} is not supported")
    from unloc_stream.limits import check_image

    check_image(img.width, img.height, where)
    channels, code = fm.IMAGE_ENCODINGS[img.encoding]
    dtype = np.dtype(code)
    row = img.width * channels * dtype.itemsize
    data = img.data
    need = img.step * (img.height - 1) + row if img.height else 0
    if img.step < row or len(data) < need:
        raise FormatError(
            f"{where}: RawImage {img.width}x{img.height} {img.encoding} with step {img.step} "
            f"needs {need} bytes of data, has {len(data)}"
        )
    if channels == 1:
        shape, strides = (img.height, img.width), (img.step, dtype.itemsize)
    else:
        shape, strides = (
            (img.height, img.width, channels),
            (img.step, channels * dtype.itemsize, dtype.itemsize),
        )
    image = np.ndarray(shape, dtype=dtype, buffer=data, strides=strides)
    return RawImageMsg(_ns(img.timestamp), img.frame_id, image, img.encoding)


def decode(msg: _Message) -> Any:
    """Typed value of a message: PointCloudMsg, RawImageMsg, CompressedImageMsg, PoseMsg, FrameTransformMsg,
    LocationFixMsg, a dict (json), or the protobuf message of another Foxglove schema."""
    where = f"{msg.topic} at log time {msg.log_time_ns}"
    if msg.message_encoding == "json":
        try:
            return json.loads(msg.data)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise FormatError(f"{where}: invalid JSON message: {exc}") from None
        except RecursionError:  # `[[[[...` a hundred thousand deep
            raise FormatError(f"{where}: invalid JSON message: nested too deeply") from None
    if msg.message_encoding != "protobuf":
        raise FormatError(f"{where}: cannot decode message encoding {msg.message_encoding!r}")
    pb = fm.message_class(msg.schema_name)()
    try:
        pb.ParseFromString(msg.data)
    except DecodeError as exc:
        raise FormatError(f"{where}: invalid {msg.schema_name} protobuf: {exc}") from None
    name = msg.schema_name
    if name == fm.POINT_CLOUD:
        return decode_point_cloud(pb, where)
    if name == fm.RAW_IMAGE:
        return decode_raw_image(pb, where)
    if name == fm.COMPRESSED_IMAGE:
        return CompressedImageMsg(_ns(pb.timestamp), pb.frame_id, pb.data, pb.format)
    if name == fm.POSE_IN_FRAME:
        return PoseMsg(_ns(pb.timestamp), pb.frame_id, _vec(pb.pose.position), _quat(pb.pose.orientation))
    if name == fm.FRAME_TRANSFORM:
        return FrameTransformMsg(
            _ns(pb.timestamp), pb.parent_frame_id, pb.child_frame_id, _vec(pb.translation), _quat(pb.rotation)
        )
    if name == fm.LOCATION_FIX:
        cov = np.zeros((3, 3))
        if len(pb.position_covariance) == 9:
            cov = np.array(pb.position_covariance, dtype=np.float64).reshape(3, 3)
        return LocationFixMsg(
            _ns(pb.timestamp),
            pb.frame_id,
            pb.latitude,
            pb.longitude,
            pb.altitude,
            cov,
            pb.position_covariance_type,
        )
    return pb
