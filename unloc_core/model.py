"""UnLoc: one network with a LiDAR, a camera and a radar stream, modality encodings and a shared regressor."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from torch import nn

from unloc_core.config import ModelConfig
from unloc_core.image_stream import ImageStream
from unloc_core.lidar_stream import LidarStream
from unloc_core.preprocess import SensorBatch
from unloc_core.regression import RegressionModule
from unloc_core.resnet import load_resnet_prefix, read_resnet_state_dict
from unloc_core.sensors import Modality, SensorSet

MODALITY_INDEX = {Modality.LIDAR: 0, Modality.CAMERA: 1, Modality.RADAR: 2}


class UnLoc(nn.Module):
    """forward({sensor: SensorBatch}) → {sensor: (t_norm (B, 3), logq (B, 3))}; `sensors` (the sensor set
    it is built for) names the cameras of camera_streams 'each'; `own_cameras` names them outright."""

    def __init__(self, cfg: ModelConfig, sensors: SensorSet | None = None,
                 own_cameras: Sequence[str] | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        own_cameras = tuple(own_cameras) if own_cameras is not None else cfg.own_camera_streams(sensors)
        self.lidar = LidarStream(cfg)
        self.camera = ImageStream(cfg, 3, cfg.image_size)
        self.radar = ImageStream(cfg, 1, cfg.radar_size)
        # Learnable modality encodings (LiDAR, camera, radar), added to each stream's feature.
        self.modality_encoding = nn.Parameter(torch.randn(3, cfg.feature_dim) * 0.02)
        self.regression = RegressionModule(cfg.feature_dim, cfg.shared_fc, cfg.head_fc)
        # Cameras named in cfg.camera_streams get a stream of their own (docs/model.md, "Third round").
        # Built last, so the other modules start from the same weights as with one shared stream.
        self.cameras = nn.ModuleDict(
            {name: ImageStream(cfg, 3, cfg.image_size) for name in own_cameras}
        )

    def features(self, batch: SensorBatch) -> torch.Tensor:
        """(B, D) feature of one sensor's batch, with its modality encoding added."""
        if batch.modality is Modality.LIDAR:
            f = self.lidar(batch.tensors["features"], batch.tensors["coords"], batch.size)
        else:
            f = self.image_stream(batch.sensor, batch.modality)(batch.tensors["image"])
        return f + self.modality_encoding[MODALITY_INDEX[batch.modality]]

    def image_stream(self, sensor: str, modality: Modality) -> ImageStream:
        """The image stream that a camera or a radar goes through."""
        if modality is Modality.RADAR:
            return self.radar
        if sensor in self.cameras:  # a ModuleDict has no .get
            return self.cameras[sensor]
        return self.camera

    def camera_stream_modules(self) -> list[ImageStream]:
        """The shared camera stream, then the cameras' own streams."""
        return [self.camera, *self.cameras.values()]

    def forward(self, batches: dict[str, SensorBatch]) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """Each sensor's batch through its stream and the shared regressor."""
        if not batches:
            raise ValueError("empty sensor set: give at least one sensor's batch")
        return {sensor: self.regression(self.features(b)) for sensor, b in batches.items()}

    def load_resnet_weights(self, path: str | Path, streams: tuple[str, ...] = ("camera", "radar")) -> int:
        """Load a torchvision-named resnet152 state_dict into the ResNet prefix of the given streams."""
        state = read_resnet_state_dict(path)
        count = 0
        for name in streams:
            if name not in ("camera", "radar"):
                raise ValueError(f"unknown image stream {name!r} (camera, radar)")
            targets = self.camera_stream_modules() if name == "camera" else [self.radar]
            for stream in targets:
                count += load_resnet_prefix(stream.resnet, state, str(path))
        return count


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
