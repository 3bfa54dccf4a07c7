"""Decoded MCAP sensor messages → the model's frames (LidarFrame, ImageFrame, RadarFrame).

Training, scoring and the live worker all go through `to_frame`, so a frame looks the same whether it
came from a file or from Zenoh.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from unloc_core.frames import Frame, ImageFrame, LidarFrame, RadarFrame
from unloc_core.sensors import Modality
from unloc_stream.datasets import navtech
from unloc_stream.datasets.velodyne import points_to_xyzi
from unloc_stream.errors import ConfigError, FormatError


def _timestamp_ns(decoded: Any) -> int:
    return int(decoded.timestamp_ns)


def lidar_frame(decoded: Any, source: str = "point cloud") -> LidarFrame:
    """A PointCloud message (structured points with x, y, z[, intensity]) as (N, 4) float32, finite only."""
    points = decoded.points
    names = points.dtype.names or ()
    missing = [n for n in ("x", "y", "z") if n not in names]
    if missing:
        raise FormatError(
            f"{source}: point cloud lacks field(s) {', '.join(missing)} (has {', '.join(names)})"
        )
    if "intensity" in names:
        xyzi = points_to_xyzi(points)
    else:
        xyzi = np.zeros((points.shape[0], 4), dtype=np.float32)
        for i, name in enumerate(("x", "y", "z")):
            xyzi[:, i] = points[name]
    # Sources such as Apollo keep NaN points in the file; the model gets only finite ones.
    finite = np.isfinite(xyzi[:, :3]).all(axis=1)
    if not finite.all():
        xyzi = xyzi[finite]
    return LidarFrame(points=xyzi, timestamp_ns=_timestamp_ns(decoded))


def image_frame(decoded: Any, source: str = "image") -> ImageFrame:
    """A RawImage message (the Bayer mosaic, or rgb8/bgr8/mono8) as an ImageFrame; UnlocError naming the
    frame for an image without pixels (0 × 0 made OpenCV's demosaicing raise), or one smaller than the
    2 × 2 a Bayer mosaic needs."""
    image = np.asarray(decoded.image)
    height, width = (image.shape[:2] if image.ndim >= 2 else (0, 0))
    if height < 2 or width < 2:
        raise FormatError(f"{source}: image of {width} × {height} pixels: no image "
                          "(at least 2 × 2 is needed)")
    return ImageFrame(image=image, timestamp_ns=_timestamp_ns(decoded), encoding=str(decoded.encoding))


def radar_frame(decoded: Any, source: str = "radar") -> RadarFrame:
    """A CompressedImage message holding the Navtech polar PNG as fft/255 and encoder azimuths."""
    fmt = str(getattr(decoded, "format", "png")).lower()
    if fmt != "png":
        raise FormatError(f"{source}: radar image format {fmt!r}, expected the Navtech polar 'png'")
    scan = navtech.parse_png(bytes(decoded.data), source)
    fft = scan.fft.astype(np.float32) * np.float32(1.0 / 255.0)
    return RadarFrame(
        fft=fft,
        azimuths=scan.azimuths_rad,
        timestamp_ns=_timestamp_ns(decoded),
        resolution_m=navtech.RESOLUTION_M,
    )


def to_frame(sensor: str, decoded: Any, modality: Modality | None = None) -> Frame:
    """The unloc_core frame of one decoded sensor message, chosen by the sensor's modality (the rig's;
    without one, the default rig's for that name)."""
    if modality is None:
        from unloc_stream.rig import default_sensors

        try:
            modality = default_sensors().modality_of(sensor)
        except ValueError as exc:
            raise ConfigError(f"unknown sensor {sensor!r}: {exc}") from None
    source = f"/{sensor} at {_timestamp_ns(decoded)} ns"
    if modality is Modality.LIDAR:
        return lidar_frame(decoded, source)
    if modality is Modality.CAMERA:
        return image_frame(decoded, source)
    return radar_frame(decoded, source)
