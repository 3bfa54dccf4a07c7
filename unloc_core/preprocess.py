"""Decoded frames → model tensors: cylinder partition, radar polar → Cartesian, demosaic and resize.

`Preprocessor.prepare(sensor, frame)` turns one frame into a `SensorInput` (CPU tensors, picklable,
so the trainer can cache it); `collate(sensor, inputs)` stacks several into a `SensorBatch`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import TYPE_CHECKING

import cv2
import numpy as np

from unloc_core.config import ModelConfig
from unloc_core.frames import Frame, ImageFrame, LidarFrame, RadarFrame
from unloc_core.sensors import Modality

if TYPE_CHECKING:  # torch is imported where tensors are made, so decoder processes can do without it
    import torch

# ImageNet statistics: the ResNet prefix expects them (a user's torchvision weights were trained so).
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)

_BAYER_CODES = {
    "bayer_rggb8": cv2.COLOR_BayerRGGB2RGB,
    "bayer_gbrg8": cv2.COLOR_BayerGBRG2RGB,
    "bayer_grbg8": cv2.COLOR_BayerGRBG2RGB,
    "bayer_bggr8": cv2.COLOR_BayerBGGR2RGB,
}


@dataclass
class SensorInput:
    """One preprocessed frame: tensors keyed by name ('features', 'voxels' for LiDAR; 'image').

    `Preprocessor.prepare_arrays` fills `tensors` with the numpy arrays instead; `as_tensors` converts.
    """

    sensor: str
    modality: Modality
    tensors: dict[str, torch.Tensor | np.ndarray]
    timestamp_ns: int


@dataclass
class SensorBatch:
    """Several frames of one sensor ready for the network.

    LiDAR: 'features' (P, 9) float32, 'coords' (P, 4) int64 (sample, rho, theta, z voxel).
    Camera and radar: 'image' (B, C, H, W) float32.
    """

    sensor: str
    modality: Modality
    tensors: dict[str, torch.Tensor]
    timestamps_ns: list[int] = field(default_factory=list)

    @property
    def size(self) -> int:
        """Number of samples in the batch."""
        return len(self.timestamps_ns)

    def to(self, device: torch.device | str) -> SensorBatch:
        """The same batch with every tensor on `device`."""
        moved = {k: v.to(device, non_blocking=True) for k, v in self.tensors.items()}
        return SensorBatch(self.sensor, self.modality, moved, list(self.timestamps_ns))


def cylinder_features(points: np.ndarray, cfg: ModelConfig) -> tuple[np.ndarray, np.ndarray]:
    """Cylinder3D partition of (N, 4) x y z intensity points.

    Returns (features (N, 9) float32, voxel (N, 3) int64): the features are the offset from the voxel
    centre (rho, theta, z), the polar coordinates (rho, theta, z), x, y and the intensity; points outside
    the grid bounds are clipped into the border voxels.
    """
    xyz = points[:, :3].astype(np.float32, copy=False)
    rho = np.sqrt(xyz[:, 0] ** 2 + xyz[:, 1] ** 2)
    theta = np.arctan2(xyz[:, 1], xyz[:, 0])
    pol = np.stack([rho, theta, xyz[:, 2]], axis=1)
    lo = np.array([cfg.rho_range[0], cfg.theta_range[0], cfg.z_range[0]], dtype=np.float32)
    hi = np.array([cfg.rho_range[1], cfg.theta_range[1], cfg.z_range[1]], dtype=np.float32)
    grid = np.array(cfg.grid_size, dtype=np.int64)
    interval = (hi - lo) / grid.astype(np.float32)
    clipped = np.clip(pol, lo, hi)
    voxel = np.floor((clipped - lo) / interval).astype(np.int64)
    np.clip(voxel, 0, grid - 1, out=voxel)
    centre = (voxel.astype(np.float32) + 0.5) * interval + lo
    feats = np.concatenate(
        [pol - centre, pol, xyz[:, :2], points[:, 3:4].astype(np.float32, copy=False)], axis=1
    )
    return feats.astype(np.float32, copy=False), voxel


_Z_UP = np.array([1.0, -1.0, -1.0, 1.0], dtype=np.float32)  # 180° about x: z-down sensor frame → z up


def _mix64(x: np.ndarray) -> np.ndarray:
    """A 64-bit integer hash (the splitmix64 finaliser), elementwise on uint64."""
    x = x.astype(np.uint64)
    with np.errstate(over="ignore"):
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def voxel_candidates(points: np.ndarray, voxel_m: float, keep: int | None) -> np.ndarray:
    """One point per `voxel_m` cube (its first return), ordered by a hash of the cube, the first `keep`.

    The order depends on where the cubes are, not on the array order of the returns, so the first k
    rows are a spatially even subset of any size k, and a dropped or added return changes at most one
    of them (its cube's representative), unlike a subset taken by array index.
    """
    cube = np.floor(points[:, :3] / voxel_m).astype(np.int64) + (1 << 20)
    key = (cube[:, 0].astype(np.uint64) << np.uint64(42)) | (cube[:, 1].astype(np.uint64) << np.uint64(21)) \
        | cube[:, 2].astype(np.uint64)
    uniq, first = np.unique(key, return_index=True)
    order = np.argsort(_mix64(uniq), kind="stable")
    rows = first[order if keep is None else order[:keep]]
    return points[rows]


def point_rows(features: np.ndarray) -> np.ndarray:
    """The (N, 4) x y z intensity points back from their `cylinder_features` rows."""
    return np.stack([features[:, 6], features[:, 7], features[:, 5], features[:, 8]], axis=1)


@lru_cache(maxsize=16)
def _radar_warp(
    az0: float, az_step: float, bins: int, res: float, cart_res: float, width: int
) -> tuple[np.ndarray, np.ndarray]:
    """The Oxford SDK's Cartesian sampling grid (bin u, azimuth row v), cached per geometry."""
    half = (width / 2 - 0.5) * cart_res if width % 2 == 0 else (width // 2) * cart_res
    coords = np.linspace(-half, half, width, dtype=np.float32)
    ys, xs = np.meshgrid(coords, -coords)
    rng = np.sqrt(ys * ys + xs * xs)
    ang = np.arctan2(ys, xs)
    ang = ang + (ang < 0).astype(np.float32) * np.float32(2 * np.pi)
    u = (rng - res / 2) / res
    u[u < 0] = 0
    # +1: one wrapped row is prepended (and appended) so the seam between the last and first
    # azimuth interpolates instead of going black.
    v = (ang - az0) / az_step + 1
    return u.astype(np.float32), v.astype(np.float32)


def radar_to_cartesian(frame: RadarFrame, cart_resolution_m: float, width: int) -> np.ndarray:
    """Polar Navtech scan → (width, width) float32 Cartesian image, x forward (up), y right."""
    fft = frame.fft
    az = np.asarray(frame.azimuths, dtype=np.float64)
    step = float(np.median(np.diff(az))) if len(az) > 1 else 0.0
    if step <= 0:
        raise ValueError("azimuths are not increasing")
    u, v = _radar_warp(float(az[0]), step, fft.shape[1], float(frame.resolution_m), cart_resolution_m, width)
    # Only the range bins the image reaches are copied (a 96 px image at 1 m needs 40 % of them).
    used = min(fft.shape[1], int(np.ceil(float(u.max()))) + 2)
    padded = np.concatenate([fft[-1:, :used], fft[:, :used], fft[:1, :used]], axis=0)
    padded = padded.astype(np.float32, copy=False)
    return cv2.remap(padded, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)


def image_to_rgb(frame: ImageFrame, sensor: str) -> np.ndarray:
    """Any supported encoding → (H, W, 3) uint8 RGB; ValueError naming the sensor on a bad image."""
    img = np.asarray(frame.image)
    enc = frame.encoding.lower()
    if img.dtype != np.uint8:
        raise ValueError(f"{sensor}: image dtype must be uint8, got {img.dtype}")
    if enc in _BAYER_CODES or enc == "mono8":
        if img.ndim != 2:
            shape = "x".join(map(str, img.shape))
            raise ValueError(f"{sensor}: {enc} image must have 1 channel (H, W), got shape {shape}")
        if enc == "mono8":
            return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
        return cv2.cvtColor(np.ascontiguousarray(img), _BAYER_CODES[enc])
    if enc in ("rgb8", "bgr8"):
        if img.ndim != 3 or img.shape[2] != 3:
            shape = "x".join(map(str, img.shape))
            raise ValueError(f"{sensor}: {enc} image must have 3 channels (H, W, 3), got shape {shape}")
        return img if enc == "rgb8" else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    known = ", ".join([*_BAYER_CODES, "rgb8", "bgr8", "mono8"])
    raise ValueError(f"{sensor}: unsupported image encoding {frame.encoding!r} (known: {known})")


def as_tensors(item: SensorInput) -> SensorInput:
    """The input with its numpy arrays wrapped as torch tensors (no copy); tensors stay as they are."""
    import torch

    tensors = {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in item.tensors.items()}
    return replace(item, tensors=tensors)


# The ModelConfig fields preprocessing reads; a change of any other field (the network's sizes,
# camera_streams) leaves the prepared inputs valid.
PREPROCESS_FIELDS = ("grid_size", "image_size", "lidar_z_up", "max_points", "point_candidates",
                     "point_selection", "point_voxel_m", "radar_norm", "radar_resolution_m", "radar_size",
                     "rho_range", "theta_range", "z_range")


def preprocess_id(cfg: ModelConfig) -> str:
    """What the prepared inputs of `cfg` depend on, as text (part of the prepared-input cache key)."""
    return repr(sorted((f, getattr(cfg, f)) for f in PREPROCESS_FIELDS))


FRAME_MODALITY: dict[type, Modality] = {LidarFrame: Modality.LIDAR, ImageFrame: Modality.CAMERA,
                                         RadarFrame: Modality.RADAR}


def frame_modality(frame: object, sensor: str = "frame") -> Modality:
    """The modality a frame is of (a LidarFrame is LiDAR, ...); ValueError naming the sensor for others."""
    modality = FRAME_MODALITY.get(type(frame))
    if modality is None:
        raise ValueError(f"{sensor}: expected a LidarFrame, ImageFrame or RadarFrame, "
                         f"got {type(frame).__name__}")
    return modality


class Preprocessor:
    """Frames of any sensor → SensorInput / SensorBatch with the sizes of one ModelConfig."""

    def __init__(self, cfg: ModelConfig) -> None:
        self.cfg = cfg

    def prepare(self, sensor: str, frame: Frame) -> SensorInput:
        """One frame → CPU tensors; ValueError naming the sensor for unusable input."""
        return as_tensors(self.prepare_arrays(sensor, frame))

    def prepare_arrays(self, sensor: str, frame: Frame) -> SensorInput:
        """As `prepare`, with numpy arrays in place of the tensors (no torch: for decoder processes)."""
        name = sensor
        modality = frame_modality(frame, name)
        if modality is Modality.LIDAR:
            tensors = self._lidar(name, frame)
        elif modality is Modality.CAMERA:
            tensors = {"image": self._camera(name, frame)}
        else:
            tensors = {"image": self._radar(name, frame)}
        return SensorInput(name, modality, tensors, int(frame.timestamp_ns))

    def _lidar(self, sensor: str, frame: LidarFrame) -> dict[str, np.ndarray]:
        pts = np.asarray(frame.points)
        if pts.ndim != 2 or pts.shape[1] < 4:
            raise ValueError(f"{sensor}: points must be (N, 4) x y z intensity, got shape {pts.shape}")
        if len(pts) == 0:
            raise ValueError(f"{sensor}: frame has zero points")
        finite = np.isfinite(pts[:, :4]).all(axis=1)
        pts = pts[finite, :4]
        if len(pts) == 0:
            raise ValueError(f"{sensor}: frame has no finite points (all {len(finite)} have NaN/inf values)")
        if self.cfg.lidar_z_up:
            pts = pts * _Z_UP
        limit = self.cfg.max_points
        if self.cfg.point_selection == "voxel":
            keep = None if limit is None else limit * self.cfg.point_candidates
            pts = voxel_candidates(pts, self.cfg.point_voxel_m, keep)
        elif limit is not None and len(pts) > limit:
            # Evenly spaced subset: deterministic, so a cached input equals a fresh one.
            pts = pts[np.linspace(0, len(pts) - 1, limit).astype(np.int64)]
        feats, voxel = cylinder_features(pts, self.cfg)
        return {"features": feats, "voxels": voxel}

    def _camera(self, sensor: str, frame: ImageFrame) -> np.ndarray:
        rgb = image_to_rgb(frame, sensor)
        size = self.cfg.image_size
        interp = cv2.INTER_AREA if rgb.shape[0] > size else cv2.INTER_LINEAR
        small = cv2.resize(rgb, (size, size), interpolation=interp).astype(np.float32) / 255.0
        small = (small - IMAGENET_MEAN) / IMAGENET_STD
        return np.ascontiguousarray(small.transpose(2, 0, 1))

    def _radar(self, sensor: str, frame: RadarFrame) -> np.ndarray:
        fft = np.asarray(frame.fft)
        az = np.asarray(frame.azimuths)
        if fft.ndim != 2 or fft.shape[0] < 2:
            raise ValueError(f"{sensor}: radar fft must be (azimuths, bins), got shape {fft.shape}")
        if az.shape != (fft.shape[0],):
            n_az = az.shape[0] if az.ndim else 0
            raise ValueError(f"{sensor}: {n_az} azimuths for {fft.shape[0]} fft rows")
        if not np.isfinite(az).all():
            raise ValueError(f"{sensor}: azimuths contain NaN/inf")
        try:
            cart = radar_to_cartesian(frame, self.cfg.radar_resolution_m, self.cfg.radar_size)
        except ValueError as exc:
            raise ValueError(f"{sensor}: {exc}") from None
        # NaN/inf power is cleaned on the small output image, not on the whole scan.
        cart = np.nan_to_num(cart, nan=0.0, posinf=1.0, neginf=0.0)
        if self.cfg.radar_norm == "standard":
            return ((cart - cart.mean()) / max(float(cart.std()), 1e-6))[None].astype(np.float32)
        # Centre the [0, 1] power around zero, as the camera inputs are.
        return ((cart - 0.5) / 0.25)[None].astype(np.float32)

    def lidar_rows(self, n: int, gen: torch.Generator | None = None) -> torch.Tensor | slice:
        """Which of a prepared scan's n candidate points go into the network: the first max_points
        (the deterministic subset), or with `gen` a fresh random max_points of them (training)."""
        import torch

        limit = self.cfg.max_points
        if limit is None or n <= limit:
            return slice(None)
        if gen is None:
            return slice(0, limit)
        return torch.randperm(n, generator=gen)[:limit].sort().values

    def collate(self, sensor: str, inputs: list[SensorInput],
                gen: torch.Generator | Sequence[torch.Generator] | None = None) -> SensorBatch:
        """Stack inputs of one sensor; LiDAR points get their sample index as the first voxel coordinate.
        `gen` draws each scan's point subset at random (training), or one generator per input does;
        without it the subset is fixed."""
        import torch

        name = sensor
        if not inputs:
            raise ValueError(f"{name}: cannot collate an empty list of inputs")
        modality = inputs[0].modality
        for item in inputs:
            if item.modality is not modality:
                raise ValueError(f"{name}: {item.modality} input of sensor {item.sensor} in its {modality} "
                                 "batch")
        stamps = [it.timestamp_ns for it in inputs]
        if modality is Modality.LIDAR:
            gens = gen if isinstance(gen, Sequence) else [gen] * len(inputs)
            picks = [self.lidar_rows(len(it.tensors["features"]), g)
                     for it, g in zip(inputs, gens, strict=True)]
            feats = torch.cat([it.tensors["features"][rows] for it, rows in zip(inputs, picks, strict=True)])
            coords = torch.cat(
                [
                    torch.cat([torch.full((len(it.tensors["voxels"][rows]), 1), b, dtype=torch.int64),
                               it.tensors["voxels"][rows]], dim=1)
                    for b, (it, rows) in enumerate(zip(inputs, picks, strict=True))
                ]
            )
            return SensorBatch(name, modality, {"features": feats, "coords": coords}, stamps)
        images = torch.stack([it.tensors["image"] for it in inputs])
        return SensorBatch(name, modality, {"image": images}, stamps)
