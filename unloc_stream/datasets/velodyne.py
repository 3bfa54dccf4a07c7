"""Oxford HDL-32E scans: the raw 106 × N PNG and the planar `.bin`, decoded to points as the SDK does.

Raw PNG rows: 0-31 intensity, 32-95 ranges (uint16 LE per laser, 2 mm ticks), 96-97 azimuth
(uint16 LE, 0.01°), 98-105 per-column int64 LE µs. Points: x = sin θ·r cos e, y = -cos θ·r cos e,
z = r sin e - 0.090805 (z down), ranges ≤ 1 m dropped, ring-major order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from unloc_stream.datasets.png_gray import decode_png_gray
from unloc_stream.errors import FormatError

ROWS = 106
LASERS = 32
RANGE_UNIT_M = 0.002
MIN_RANGE_M = 1.0
BASE_TO_FIRE_HEIGHT_M = 0.090805
ELEVATIONS_RAD = np.array(
    [
        -0.1862,
        -0.1628,
        -0.1396,
        -0.1164,
        -0.0930,
        -0.0698,
        -0.0466,
        -0.0232,
        0.0,
        0.0232,
        0.0466,
        0.0698,
        0.0930,
        0.1164,
        0.1396,
        0.1628,
        0.1862,
        0.2094,
        0.2327,
        0.2560,
        0.2793,
        0.3025,
        0.3259,
        0.3491,
        0.3723,
        0.3957,
        0.4189,
        0.4421,
        0.4655,
        0.4887,
        0.5119,
        0.5353,
    ],
    dtype=np.float64,
)

XYZI_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
"""Fields of a cloud whose source has no ring or per-point time (the planar `.bin`, SICK scanners)."""
POINT_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2"), ("time", "<f4")]
)
"""Fields of a raw-PNG cloud: ring is the laser index, time is seconds after the message time."""


@dataclass(frozen=True)
class RawScan:
    """One raw scan: ranges in 2 mm ticks and intensities (32, N), azimuth ticks (N,), column times (N,)."""

    ranges: np.ndarray
    intensity: np.ndarray
    azimuth: np.ndarray
    times_us: np.ndarray


def parse_image(image: np.ndarray, source: str) -> RawScan:
    """Split a 106 × N uint8 image into its fields; UnlocError if the size breaks the layout."""
    if image.shape[0] != ROWS:
        raise FormatError(f"{source}: Velodyne raw PNG has height {image.shape[0]}, expected {ROWS}")
    n = image.shape[1]
    if n == 0 or n % 12:
        raise FormatError(f"{source}: Velodyne raw PNG width {n} is not a positive multiple of 12")
    ranges = np.ascontiguousarray(image[32:96].T).view("<u2").T
    azimuth = np.ascontiguousarray(image[96:98].T).view("<u2").reshape(-1)
    times = np.ascontiguousarray(image[98:106].T).view("<i8").reshape(-1)
    return RawScan(ranges=ranges, intensity=image[0:32], azimuth=azimuth, times_us=times.astype(np.int64))


def parse_png(data: bytes, source: str) -> RawScan:
    """Decode and validate the bytes of one `velodyne_*/<ts>.png`."""
    return parse_image(decode_png_gray(data, source), source)


def raw_to_points(scan: RawScan, timestamp_us: int) -> np.ndarray:
    """Points of a raw scan (POINT_DTYPE, ring-major), with time relative to `timestamp_us`."""
    ranges = scan.ranges.astype(np.float64) * RANGE_UNIT_M
    theta = scan.azimuth.astype(np.float64) * (2.0 * np.pi / 36000.0)
    cos_e = np.cos(ELEVATIONS_RAD)[:, None]
    sin_e = np.sin(ELEVATIONS_RAD)[:, None]
    keep = ranges > MIN_RANGE_M
    out = np.empty(int(keep.sum()), dtype=POINT_DTYPE)
    out["x"] = (np.sin(theta)[None, :] * ranges * cos_e)[keep]
    out["y"] = (-np.cos(theta)[None, :] * ranges * cos_e)[keep]
    out["z"] = (ranges * sin_e - BASE_TO_FIRE_HEIGHT_M)[keep]
    out["intensity"] = scan.intensity.astype(np.float32)[keep]
    out["ring"] = np.broadcast_to(np.arange(LASERS, dtype=np.uint16)[:, None], ranges.shape)[keep]
    dt = (scan.times_us - int(timestamp_us)).astype(np.float64) * 1e-6
    out["time"] = np.broadcast_to(dt[None, :], ranges.shape)[keep]
    return out


def parse_bin(data: bytes, source: str) -> np.ndarray:
    """Points of a planar `.bin` (x..., y..., z..., i... float32 LE) as XYZI_DTYPE."""
    if len(data) % 16:
        raise FormatError(
            f"{source}: byte {len(data)}: size is not a multiple of 16 (planar float32 x, y, z, i)"
        )
    planar = np.frombuffer(data, dtype="<f4").reshape(4, -1)
    out = np.empty(planar.shape[1], dtype=XYZI_DTYPE)
    for i, name in enumerate(XYZI_DTYPE.names):
        out[name] = planar[i]
    return out


def points_to_xyzi(points: np.ndarray) -> np.ndarray:
    """(N, 4) float32 x, y, z, intensity from a structured cloud (the model's LiDAR input)."""
    out = np.empty((points.shape[0], 4), dtype=np.float32)
    for i, name in enumerate(("x", "y", "z", "intensity")):
        out[:, i] = points[name]
    return out
