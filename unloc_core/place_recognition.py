"""Classical place recognition: the reference every accuracy figure is printed beside.

Each query frame is placed at the pose of its most similar database frame by a well-known global
descriptor: Scan Context (Kim & Kim, IROS 2018: the highest point in each ring × sector bin, compared
over column shifts) for LiDAR, a polar power descriptor compared over azimuth shifts for radar, and a
grey thumbnail under normalised correlation for cameras. Several sensors are fused by summing their
similarity matrices after standardising each (zero mean, unit spread over the database), so no sensor's
scale dominates. Numpy and OpenCV only; no I/O.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from unloc_core.frames import Frame, ImageFrame, LidarFrame, RadarFrame
from unloc_core.sensors import Modality


@dataclass(frozen=True)
class DescriptorSettings:
    """Sizes of the three descriptors (the values are the usual ones of each method)."""

    rings: int = 20
    sectors: int = 60
    max_range_m: float = 50.0
    # LiDAR frames are z-down (the vehicle's and the Velodyne's frames): height is -z.
    lidar_z_up: bool = False
    radar_azimuths: int = 60
    radar_bins: int = 40
    radar_max_range_m: float = 60.0
    thumb_width: int = 32
    thumb_height: int = 24

    def __post_init__(self) -> None:
        for name in ("rings", "sectors", "radar_azimuths", "radar_bins", "thumb_width", "thumb_height"):
            if getattr(self, name) < 1:
                raise ValueError(f"descriptor setting {name} must be >= 1, got {getattr(self, name)}")
        if not (self.max_range_m > 0 and self.radar_max_range_m > 0):
            raise ValueError("descriptor ranges must be positive")


def scan_context(points: np.ndarray, s: DescriptorSettings) -> np.ndarray:
    """(rings, sectors) float32: the height of the highest point in each polar bin, 0 where empty."""
    pts = np.asarray(points, dtype=np.float32)
    pts = pts[np.isfinite(pts[:, :3]).all(axis=1)]
    height = pts[:, 2] if s.lidar_z_up else -pts[:, 2]
    rng = np.hypot(pts[:, 0], pts[:, 1])
    keep = rng < s.max_range_m
    rng, height = rng[keep], height[keep]
    ang = np.arctan2(pts[keep, 1], pts[keep, 0])
    ring = np.minimum((rng / s.max_range_m * s.rings).astype(np.int64), s.rings - 1)
    sector = np.minimum(((ang + np.pi) / (2 * np.pi) * s.sectors).astype(np.int64), s.sectors - 1)
    desc = np.full(s.rings * s.sectors, -np.inf, dtype=np.float32)
    np.maximum.at(desc, ring * s.sectors + sector, height)
    # Heights are taken above the lowest return so an empty bin (0) reads as "nothing there".
    floor = float(height.min()) if len(height) else 0.0
    desc = np.where(np.isfinite(desc), desc - floor + 1e-3, 0.0)
    return desc.reshape(s.rings, s.sectors).astype(np.float32)


def radar_polar(frame: RadarFrame, s: DescriptorSettings) -> np.ndarray:
    """(radar_azimuths, radar_bins) float32: the mean power in each azimuth × range cell."""
    fft = np.nan_to_num(np.asarray(frame.fft, dtype=np.float32))
    az = np.mod(np.asarray(frame.azimuths, dtype=np.float64), 2 * np.pi)
    bins = min(fft.shape[1], max(1, int(s.radar_max_range_m / max(frame.resolution_m, 1e-6))))
    row = np.minimum((az / (2 * np.pi) * s.radar_azimuths).astype(np.int64), s.radar_azimuths - 1)
    col = np.minimum(np.arange(bins) * s.radar_bins // bins, s.radar_bins - 1)
    # Sum the range bins into radar_bins columns, then the azimuth rows into radar_azimuths rows.
    by_col = np.zeros((fft.shape[0], s.radar_bins), dtype=np.float64)
    np.add.at(by_col.T, col, fft[:, :bins].T)
    by_col /= np.maximum(np.bincount(col, minlength=s.radar_bins), 1)
    desc = np.zeros((s.radar_azimuths, s.radar_bins), dtype=np.float64)
    np.add.at(desc, row, by_col)
    desc /= np.maximum(np.bincount(row, minlength=s.radar_azimuths), 1)[:, None]
    return desc.astype(np.float32)


def thumbnail(rgb: np.ndarray, s: DescriptorSettings) -> np.ndarray:
    """(thumb_height, thumb_width) float32 grey thumbnail of an (H, W, 3) uint8 RGB image."""
    grey = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    return cv2.resize(grey, (s.thumb_width, s.thumb_height), interpolation=cv2.INTER_AREA).astype(np.float32)


def describe(sensor: str, frame: Frame, s: DescriptorSettings | None = None,
             modality: Modality | None = None) -> np.ndarray:
    """The global descriptor of one frame for its sensor's `modality` (default: the frame type's);
    ValueError for a frame of another type."""
    from unloc_core.preprocess import frame_modality, image_to_rgb

    s = s or DescriptorSettings()
    modality = modality or frame_modality(frame, sensor)
    if modality is Modality.LIDAR and isinstance(frame, LidarFrame):
        return scan_context(frame.points, s)
    if modality is Modality.RADAR and isinstance(frame, RadarFrame):
        return radar_polar(frame, s)
    if modality is Modality.CAMERA and isinstance(frame, ImageFrame):
        return thumbnail(image_to_rgb(frame, sensor), s)
    raise ValueError(f"{sensor}: no descriptor for a {type(frame).__name__} of modality {modality}")


def _unit_rows(x: np.ndarray) -> np.ndarray:
    x = x - x.mean(axis=-1, keepdims=True)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-9)


def similarity(modality: Modality | str, queries: np.ndarray, database: np.ndarray) -> np.ndarray:
    """(Q, N) similarity in [-1, 1] of descriptors of one sensor of `modality`; higher is more alike.

    LiDAR and radar compare every column (sector / azimuth) shift and keep the best, so a scan taken
    with another heading still matches; cameras compare the thumbnail as it is.
    """
    q = np.asarray(queries, dtype=np.float32)
    d = np.asarray(database, dtype=np.float32)
    modality = Modality(modality)
    if modality is Modality.CAMERA:
        return _unit_rows(q.reshape(len(q), -1)) @ _unit_rows(d.reshape(len(d), -1)).T
    # Descriptors are (rows, cols) with cols the angle axis for LiDAR (rings x sectors) and rows the
    # angle axis for radar (azimuths x bins): bring the angle axis last.
    if modality is Modality.RADAR:
        q, d = q.transpose(0, 2, 1), d.transpose(0, 2, 1)
    n_shift = q.shape[2]
    db = _unit_rows(d.reshape(len(d), -1))
    best = np.full((len(q), len(d)), -np.inf, dtype=np.float32)
    for shift in range(n_shift):
        rolled = _unit_rows(np.roll(q, shift, axis=2).reshape(len(q), -1))
        np.maximum(best, rolled @ db.T, out=best)
    return best


def standardise(sim: np.ndarray) -> np.ndarray:
    """Each query's similarities to the database as z-scores, so sensors can be summed."""
    mu = sim.mean(axis=1, keepdims=True)
    sd = sim.std(axis=1, keepdims=True)
    return (sim - mu) / np.maximum(sd, 1e-9)


@dataclass(frozen=True)
class Retrieval:
    """For each query the database row it is placed at and that row's standardised similarity."""

    best: np.ndarray  # (Q,) int64
    score: np.ndarray  # (Q,) float32


def retrieve(sims: Mapping[str, np.ndarray], sensors: Sequence[str]) -> Retrieval:
    """The most similar database row per query for a sensor combination (sum of standardised sims)."""
    if not sensors:
        raise ValueError("empty sensor set")
    total = sum(standardise(sims[s]) for s in sensors)
    best = np.argmax(total, axis=1)
    return Retrieval(best.astype(np.int64), np.take_along_axis(total, best[:, None], axis=1)[:, 0])
