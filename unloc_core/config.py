"""ModelConfig: every size of the UnLoc network as data, with the `paper` and `small` presets."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from unloc_core.sensors import Modality, SensorSet

# camera_streams value: every camera of the model's sensor set gets a stream of its own.
EACH_CAMERA = "each"


@dataclass(frozen=True)
class ModelConfig:
    """All sizes of the network and its preprocessing; one code path serves every preset."""

    name: str = "custom"
    # LiDAR: cylinder grid (rho, theta, z) and its bounds; points beyond are clipped into border voxels.
    grid_size: tuple[int, int, int] = (480, 360, 32)
    rho_range: tuple[float, float] = (0.0, 50.0)
    theta_range: tuple[float, float] = (-math.pi, math.pi)
    z_range: tuple[float, float] = (-4.0, 2.0)
    max_points: int | None = None
    # The frame the grid is laid in: the sensor's own frame is z-down (Oxford, FORMATS.md), the cylinder's
    # z range is z-up (Cylinder3D), so points are turned 180° about x first (y and z negated).
    lidar_z_up: bool = True
    # Which max_points points a scan keeps: "voxel" keeps one point per point_voxel_m cube, ordered by a
    # hash of the cube (a dropped return changes at most one kept point; training draws a fresh random
    # subset of the candidates each step); "index" the evenly spaced array indices of earlier versions.
    point_selection: str = "voxel"
    point_voxel_m: float = 0.3
    # Prepared LiDAR inputs keep up to this many times max_points candidates for the per-step subsets.
    point_candidates: int = 4
    # Radar Cartesian image scaling: "standard" per image (zero mean, unit spread: the scans' power is a
    # few hundredths, so a fixed scale leaves them flat), "fixed" (power - 0.5) / 0.25 of earlier versions.
    radar_norm: str = "standard"
    point_mlp: tuple[int, ...] = (64, 128, 256, 64)
    cb_channels: int = 32
    cbd_channels: tuple[int, ...] = (64, 128, 256, 512)
    cbd_strides: tuple[tuple[int, int, int], ...] = ((2, 2, 2), (2, 2, 2), (2, 2, 1), (2, 2, 1))
    sparse_backend: str = "torch"
    # Cameras: square input after demosaic and resize; radar: Cartesian image width and m/pixel.
    image_size: int = 512
    # Camera sensors with a stream of their own; every other camera shares the `camera` stream (the
    # paper's one stream for all cameras is the default, ()). "each": every camera of the sensor set the
    # model is built for (a checkpoint stores that set).
    camera_streams: tuple[str, ...] | str = ()
    radar_size: int = 512
    radar_resolution_m: float = 0.25
    # ResNet prefix (conv1 .. layer2): base width and blocks per layer (ResNet-152: 64, (3, 8)).
    resnet_width: int = 64
    resnet_layers: tuple[int, int] = (3, 8)
    # Fine-tuning module: groups of convolutions, each group optionally followed by a 2x2 max-pool.
    ft_channels: tuple[tuple[int, ...], ...] = ((256, 256), (512, 512), (512, 512))
    ft_pool: tuple[bool, ...] = (True, True, False)
    ft_kernel: int = 5
    # Feature size D of every stream, slot attention and the regression module.
    feature_dim: int = 1024
    num_slots: int = 20
    slot_iters: int = 3
    slot_mlp_hidden: int = 1024
    shared_fc: tuple[int, ...] = (1024, 1024)
    head_fc: tuple[int, ...] = (1024, 512, 256)
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the field when a size is impossible."""
        if len(self.grid_size) != 3 or min(self.grid_size) < 1:
            raise ValueError(f"config {self.name}: grid_size must be 3 positive ints, got {self.grid_size}")
        for rng_name in ("rho_range", "theta_range", "z_range"):
            lo, hi = getattr(self, rng_name)
            if not hi > lo:
                raise ValueError(f"config {self.name}: {rng_name} must be increasing, got {(lo, hi)}")
        if len(self.cbd_channels) != len(self.cbd_strides):
            raise ValueError(f"config {self.name}: cbd_channels and cbd_strides differ in length")
        if len(self.ft_channels) != len(self.ft_pool):
            raise ValueError(f"config {self.name}: ft_channels and ft_pool differ in length")
        if self.ft_kernel % 2 != 1:
            raise ValueError(f"config {self.name}: ft_kernel must be odd, got {self.ft_kernel}")
        if self.image_size < 32 or self.radar_size < 32:
            raise ValueError(f"config {self.name}: image_size and radar_size must be >= 32")
        if self.num_slots < 1 or self.slot_iters < 1:
            raise ValueError(f"config {self.name}: num_slots and slot_iters must be >= 1")
        if self.max_points is not None and self.max_points < 1:
            raise ValueError(f"config {self.name}: max_points must be positive or None")
        if isinstance(self.camera_streams, str):
            if self.camera_streams != EACH_CAMERA:
                raise ValueError(f"config {self.name}: camera_streams must be camera names or "
                                 f"{EACH_CAMERA!r}")
        elif len(set(self.camera_streams)) != len(self.camera_streams):
            raise ValueError(f"config {self.name}: camera_streams names a camera twice")
        if self.point_selection not in ("voxel", "index"):
            raise ValueError(f"config {self.name}: point_selection must be 'voxel' or 'index'")
        if not (self.point_voxel_m > 0 and self.point_candidates >= 1):
            raise ValueError(f"config {self.name}: point_voxel_m must be > 0 and point_candidates >= 1")
        if self.radar_norm not in ("standard", "fixed"):
            raise ValueError(f"config {self.name}: radar_norm must be 'standard' or 'fixed'")
        if self.sparse_backend not in ("torch", "gather_scatter", "spconv"):
            raise ValueError(f"config {self.name}: sparse_backend must be 'torch', 'gather_scatter' or "
                             "'spconv'")

    @property
    def lidar_out_shape(self) -> tuple[int, int, int]:
        """Spatial size of the sparse tensor after CB + all CBD blocks (kernel 3, padding 1)."""
        shape = list(self.grid_size)
        for stride in self.cbd_strides:
            shape = [(s + 2 - 3) // st + 1 for s, st in zip(shape, stride, strict=True)]
        return (shape[0], shape[1], shape[2])

    def feature_map_size(self, size: int) -> int:
        """Side of the image stream's token grid for a square input of `size` pixels."""
        side = size
        for _ in range(3):  # conv1 /2, max-pool /2, layer2 /2 (all with 'same' padding: ceil)
            side = (side + 1) // 2
        for pooled in self.ft_pool:
            if pooled:
                side //= 2
        if side < 1:
            raise ValueError(f"config {self.name}: input of {size} px leaves no tokens after fine-tuning")
        return side

    def own_camera_streams(self, sensors: SensorSet | None) -> tuple[str, ...]:
        """The cameras with a stream of their own for a model of `sensors`; ValueError naming a camera_streams
        entry that is not one of its cameras (without a sensor set, 'each' is none)."""
        if self.camera_streams == EACH_CAMERA:
            return sensors.with_modality(Modality.CAMERA) if sensors is not None else ()
        names = tuple(self.camera_streams)
        if sensors is not None:
            cameras = sensors.with_modality(Modality.CAMERA)
            for name in names:
                if name in sensors and name not in cameras:
                    raise ValueError(f"config {self.name}: camera_streams names {name!r}, not a camera "
                                     f"(cameras: {', '.join(cameras) or 'none'})")
        return names

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python form (lists, numbers, strings) for checkpoints and JSON."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Inverse of to_dict; unknown keys raise ValueError so a newer checkpoint fails clearly."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"model config has unknown fields: {', '.join(unknown)}")
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            if isinstance(value, list):
                value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
            kwargs[key] = value
        return cls(**kwargs)

    def with_(self, **changes: Any) -> ModelConfig:
        """A copy with some fields changed (a custom preset)."""
        return replace(self, **changes)


PAPER = ModelConfig(name="paper")

# Sized for 2 CPU cores: a batch-6 training step with all six sensors well under one second
# (see docs/model.md for the measurements behind each number).
SMALL = ModelConfig(
    name="small",
    grid_size=(48, 36, 16),
    # z-up sensor frame: the ground lies 1.9–2.5 m below the Velodynes, roofs up to 6 m above them.
    z_range=(-3.0, 5.0),
    max_points=1024,
    point_mlp=(32, 64, 64, 16),
    cb_channels=16,
    cbd_channels=(16, 24, 32, 64),
    image_size=96,
    camera_streams=EACH_CAMERA,
    radar_size=96,
    radar_resolution_m=1.0,
    resnet_width=16,
    resnet_layers=(1, 2),
    ft_channels=((64,), (96,), (128,)),
    ft_pool=(True, True, False),
    ft_kernel=3,
    feature_dim=128,
    num_slots=8,
    slot_iters=3,
    slot_mlp_hidden=128,
    shared_fc=(256, 256),
    head_fc=(256, 128, 64),
)

# What checkpoints of format version 1 (before these fields existed) were trained with.
LEGACY_PREPROCESS: dict[str, Any] = {"lidar_z_up": False, "point_selection": "index", "radar_norm": "fixed"}

PRESETS: dict[str, ModelConfig] = {"paper": PAPER, "small": SMALL}


def preset(name: str, /, **overrides: Any) -> ModelConfig:
    """The named preset ('paper' or 'small'), optionally with fields overridden (a custom config)."""
    if name not in PRESETS:
        raise ValueError(f"unknown model preset {name!r} (known: {', '.join(PRESETS)})")
    cfg = PRESETS[name]
    return cfg.with_(name=overrides.pop("name", f"{name}-custom"), **overrides) if overrides else cfg
