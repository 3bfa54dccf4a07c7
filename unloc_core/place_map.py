"""Retrieval refinement: the network's own per-sensor features as a place descriptor against a map of the
training drives, and a pose from the nearest places.

This goes beyond the paper (which regresses the pose only). Absolute pose regression trained on a few
drives learns the training frames rather than the places, so a frame of another day regresses far off,
while the network's early features still say which training frame looks alike. The descriptor is taken
where the features are still spatial: for LiDAR the point MLP's features scattered into the cylinder grid
(max over z; max-pooled to `rings` × all sectors beside averaged to `avg_rings` × all sectors, each view
unit-normalised); for cameras the ResNet prefix's feature map (average-pooled
to `side` × `side`); for radar its first convolution (`radar_side` × `radar_side`). Each is centred,
projected on the map's principal axes and normalised, so a dot product is a cosine similarity. The pose
is the mean of the best `k` map frames that lie within `radius_m` of the best one (interpolating between
neighbouring training frames).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from unloc_core.config import ModelConfig
from unloc_core.geometry import fuse_poses, quat_multiply
from unloc_core.preprocess import SensorBatch, cylinder_features, point_rows
from unloc_core.sensors import Modality

DESCRIPTOR_VERSION = 2
"""2: LiDAR grids maxed and averaged over rings, 512 axes (version 1, read too: maxed only, 256 axes)."""


@dataclass(frozen=True)
class MapSettings:
    """Descriptor and neighbour settings; stored with the map."""

    rings: int = 24
    side: int = 6
    radar_side: int = 24
    dims: int = 512
    # The LiDAR grid is maxed to `rings` and averaged to `avg_rings` (0: that view left out). The maximum
    # keeps each cell's strongest feature, the average every feature's evidence; each view alone put 1-3
    # of the accuracy bench's 158 test frames 45-190 m off (a near tie with a far street), the two side
    # by side none, and 512 axes keep the low-variance directions that tell two similar streets apart
    # (figures: docs/model.md, "Retrieval refinement", from tools/bench/place_descriptors.py).
    avg_rings: int = 12
    k: int = 4
    radius_m: float = 3.0
    # Also compare LiDAR and radar frames turned by 180° about the vertical: a street driven the other
    # way matches its map frames with the heading turned (off by default: on drives in the map's
    # direction it adds wrong matches, L2 0.61 -> 3.19 m on the demo's test drive).
    turned: bool = False

    def __post_init__(self) -> None:
        if (min(self.side, self.radar_side, self.dims, self.k) < 1 or not self.radius_m > 0
                or min(self.rings, self.avg_rings) < 0 or self.rings + self.avg_rings < 1):
            raise ValueError(f"bad place-map settings {self}")


_SETTING_KEYS = ("rings", "side", "radar_side", "dims", "k", "radius_m", "turned", "avg_rings")
_TURN = np.array([0.0, 0.0, 1.0, 0.0])  # 180° about z (x, y, z, w)


def turned_batch(batch: SensorBatch, cfg: ModelConfig) -> SensorBatch | None:
    """The batch as seen by the sensor turned 180° about the vertical (x and y negated), or None for
    cameras (a turned camera sees another scene)."""
    if batch.modality is Modality.CAMERA:
        return None
    if batch.modality is Modality.RADAR:
        return replace(batch, tensors={**batch.tensors, "image": torch.flip(batch.tensors["image"], (2, 3))})
    points = point_rows(batch.tensors["features"].cpu().numpy())
    points[:, :2] *= -1.0
    feats, voxels = cylinder_features(points, cfg)
    coords = batch.tensors["coords"].clone()
    coords[:, 1:] = torch.from_numpy(voxels).to(coords)
    features = torch.from_numpy(feats).to(batch.tensors["features"])
    return replace(batch, tensors={**batch.tensors, "features": features, "coords": coords})


def lidar_grid(model: torch.nn.Module, batch: SensorBatch) -> torch.Tensor:
    """(B, C, rings, sectors) the LiDAR point MLP's features scattered into the cylinder grid (scatter-max,
    as the stream does), max over z; empty cells 0."""
    stream = model.lidar
    x = stream.voxelize(stream.point_mlp(batch.tensors["features"]), batch.tensors["coords"], batch.size)
    rho, theta, _ = stream.voxelize.grid_size
    idx = x.indices
    cells = (idx[:, 0] * rho + idx[:, 1]) * theta + idx[:, 2]
    c = x.features.shape[1]
    dense = x.features.new_full((batch.size * rho * theta, c), -1e4)
    dense = dense.scatter_reduce(0, cells[:, None].expand(-1, c), x.features, "amax", include_self=True)
    dense = torch.where(dense < -1e3, torch.zeros_like(dense), dense)
    return dense.view(batch.size, rho, theta, c).permute(0, 3, 1, 2)


def grid_descriptor(grid: torch.Tensor, settings: MapSettings) -> torch.Tensor:
    """(B, F) the LiDAR descriptor of a `lidar_grid`: its max-pooled and its averaged views over rings,
    each centred; side by side each is of unit length, so both weigh alike in a cosine."""
    rho, theta = grid.shape[2], grid.shape[3]
    views = []
    if settings.rings:
        views.append(_centred(F.adaptive_max_pool2d(grid, (min(settings.rings, rho), theta))))
    if settings.avg_rings:
        views.append(_centred(F.adaptive_avg_pool2d(grid, (min(settings.avg_rings, rho), theta))))
    return views[0] if len(views) == 1 else torch.cat([_unit(v) for v in views], dim=1)


def raw_descriptor(model: torch.nn.Module, batch: SensorBatch, settings: MapSettings) -> torch.Tensor:
    """(B, F) float32 spatial features of one sensor's batch (before the map's projection)."""
    if batch.modality is Modality.LIDAR:
        return grid_descriptor(lidar_grid(model, batch), settings)
    stream = model.image_stream(batch.sensor, batch.modality)
    img = batch.tensors["image"]
    if stream.radar_conv is not None:
        # The radar's ResNet features are dominated by speckle; its first convolution keeps the
        # layout of the scan (measured in docs/model.md, "Retrieval refinement").
        return _centred(F.adaptive_avg_pool2d(stream.radar_conv(img), settings.radar_side))
    return _centred(F.adaptive_avg_pool2d(stream.resnet(img), settings.side))


def _centred(pooled: torch.Tensor) -> torch.Tensor:
    flat = pooled.flatten(1).float()
    return flat - flat.mean(dim=1, keepdim=True)


def _unit(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm(dim=1, keepdim=True).clamp(min=1e-9)


@dataclass
class SensorPlaces:
    """One sensor's map: projection (mean (F,), axes (F, d)), unit descriptors (N, d) and poses."""

    mean: torch.Tensor
    axes: torch.Tensor
    descriptors: torch.Tensor
    positions: np.ndarray
    quats_xyzw: np.ndarray

    def project(self, raw: torch.Tensor) -> torch.Tensor:
        """Raw (B, F) features → unit (B, d) descriptors in this map's space."""
        z = (raw.float() - self.mean) @ self.axes
        return _unit(z)


def fit_places(raw: torch.Tensor, positions: np.ndarray, quats_xyzw: np.ndarray, dims: int) -> SensorPlaces:
    """Principal axes of a sensor's map features (at most `dims`) and the projected map."""
    raw = raw.float()
    mean = raw.mean(dim=0)
    centred = raw - mean
    d = max(1, min(dims, centred.shape[0] - 1, centred.shape[1]))
    _, _, v = torch.linalg.svd(centred, full_matrices=False)
    axes = v[:d].T.contiguous()
    places = SensorPlaces(mean, axes, torch.empty(0), np.asarray(positions, np.float64),
                          np.asarray(quats_xyzw, np.float64))
    places.descriptors = places.project(raw)
    return places


@dataclass
class PlaceMap:
    """Per-sensor maps of the training frames; `locate` gives poses for a batch of descriptors."""

    sensors: dict[str, SensorPlaces]
    settings: MapSettings = field(default_factory=MapSettings)

    def locate(self, sensor: str, raw: torch.Tensor, raw_turned: torch.Tensor | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions (B, 3), quaternions (B, 4) and best similarities (B,) for raw descriptors; with
        `raw_turned` (the frames turned 180°) a map frame matched turned gives its heading turned."""
        if sensor not in self.sensors:
            raise ValueError(f"{sensor}: the place map has no frames of this sensor "
                             f"(it has {', '.join(self.sensors)})")
        places = self.sensors[sensor]
        sim = (places.project(raw.cpu()) @ places.descriptors.float().T).numpy()
        turned = np.zeros(sim.shape, dtype=bool)
        if raw_turned is not None:
            sim_t = (places.project(raw_turned.cpu()) @ places.descriptors.float().T).numpy()
            turned = sim_t > sim
            sim = np.maximum(sim, sim_t)
        k = min(self.settings.k, sim.shape[1])
        top = np.argsort(-sim, axis=1)[:, :k]
        pos = np.zeros((len(sim), 3))
        quat = np.zeros((len(sim), 4))
        for row, cand in enumerate(top):
            near = np.linalg.norm(places.positions[cand] - places.positions[cand[0]], axis=1)
            chosen = cand[(near <= self.settings.radius_m) & (turned[row, cand] == turned[row, cand[0]])]
            quats = places.quats_xyzw[chosen]
            if turned[row, cand[0]]:
                quats = quat_multiply(quats, np.broadcast_to(_TURN, quats.shape))
            pos[row], quat[row] = fuse_poses(places.positions[chosen], quats)
        return pos, quat, sim[np.arange(len(sim)), top[:, 0]]

    @torch.no_grad()
    def locate_batch(self, model: torch.nn.Module, batch: SensorBatch
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`locate` for a batch of prepared frames (its descriptors, and turned ones where they apply)."""
        raw = raw_descriptor(model, batch, self.settings)
        other = turned_batch(batch, model.cfg) if self.settings.turned else None
        return self.locate(batch.sensor, raw,
                           raw_descriptor(model, other, self.settings) if other is not None else None)

    def to_state(self) -> dict[str, Any]:
        """Tensors and plain values only (a weights-only checkpoint loads it)."""
        return {
            "version": DESCRIPTOR_VERSION,
            "settings": {k: getattr(self.settings, k) for k in _SETTING_KEYS},
            "sensors": {
                s: {"mean": p.mean, "axes": p.axes.half(), "descriptors": p.descriptors.half(),
                    "positions": torch.from_numpy(p.positions), "quats": torch.from_numpy(p.quats_xyzw)}
                for s, p in self.sensors.items()
            },
        }

    @classmethod
    def from_state(cls, state: Mapping[str, Any], where: str = "checkpoint") -> PlaceMap:
        """Inverse of to_state; ValueError naming `where` when a part is missing or inconsistent."""
        try:
            if state["version"] not in (1, DESCRIPTOR_VERSION):
                raise ValueError(f"place map version {state['version']}, this unloc reads 1 to "
                                 f"{DESCRIPTOR_VERSION}")
            stored = dict(state["settings"])
            if state["version"] == 1:
                stored["avg_rings"] = 0
            settings = MapSettings(**{k: stored[k] for k in _SETTING_KEYS if k in stored})
            sensors = {}
            for name, p in state["sensors"].items():
                places = SensorPlaces(p["mean"].float(), p["axes"].float(), p["descriptors"].float(),
                                      p["positions"].double().numpy(), p["quats"].double().numpy())
                n = len(places.descriptors)
                if (places.axes.shape != (len(places.mean), places.descriptors.shape[1])
                        or places.positions.shape != (n, 3) or places.quats_xyzw.shape != (n, 4) or n == 0):
                    raise ValueError(f"place map of {name}: inconsistent shapes")
                sensors[str(name)] = places
        except (KeyError, TypeError, AttributeError) as exc:
            raise ValueError(f"{where}: malformed place map ({exc!r})") from None
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
        return cls(sensors, settings)


@torch.no_grad()
def build_place_map(model: torch.nn.Module,
                    batches: Mapping[str, Iterable[tuple[SensorBatch, np.ndarray, np.ndarray]]],
                    settings: MapSettings | None = None) -> PlaceMap:
    """The map of every given frame: {sensor: iterable of (batch, positions (B, 3), quats (B, 4))}. The
    batches are consumed one at a time (a generator keeps only one in memory)."""
    settings = settings or MapSettings()
    model.eval()
    sensors = {}
    for sensor, parts in batches.items():
        raw, pos, quat = [], [], []
        for batch, p, q in parts:
            raw.append(raw_descriptor(model, batch, settings).cpu())
            pos.append(p)
            quat.append(q)
        if raw:
            sensors[sensor] = fit_places(torch.cat(raw), np.concatenate(pos), np.concatenate(quat),
                                         settings.dims)
    return PlaceMap(sensors, settings)
