"""Decoded sensor frames: the model's inputs, independent of any file or transport."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LidarFrame:
    """A point cloud in the sensor frame: points is (N, 4) float32 x, y, z, intensity."""

    points: np.ndarray
    timestamp_ns: int


@dataclass(frozen=True)
class ImageFrame:
    """A camera image: (H, W) uint8 Bayer mosaic with encoding 'bayer_rggb8' / 'bayer_gbrg8' ...,
    or (H, W, 3) uint8 with encoding 'rgb8' / 'bgr8', or (H, W) with 'mono8'."""

    image: np.ndarray
    timestamp_ns: int
    encoding: str


@dataclass(frozen=True)
class RadarFrame:
    """A Navtech polar scan: fft is (A, B) float32 power in [0, 1] (A azimuths, B range bins),
    azimuths (A,) radians, bin size in metres."""

    fft: np.ndarray
    azimuths: np.ndarray
    timestamp_ns: int
    resolution_m: float = 0.0432


Frame = LidarFrame | ImageFrame | RadarFrame
