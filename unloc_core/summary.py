"""Stage-by-stage output shapes and parameter counts of UnLoc for a dummy input of a config's sizes."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from unloc_core.config import ModelConfig
from unloc_core.frames import ImageFrame, LidarFrame, RadarFrame
from unloc_core.model import UnLoc, count_parameters
from unloc_core.preprocess import Preprocessor
from unloc_core.sensors import Modality, SensorSet
from unloc_core.sparse import SparseTensor


def dummy_frames(cfg: ModelConfig, points: int = 20000, seed: int = 0) -> dict[str, Any]:
    """One LiDAR scan, camera image and radar scan of plausible sizes (Oxford-like), random content, keyed
    by their modality (lidar, camera, radar)."""
    rng = np.random.default_rng(seed)
    rho = rng.uniform(1.0, cfg.rho_range[1], points)
    th = rng.uniform(-np.pi, np.pi, points)
    z = rng.uniform(cfg.z_range[0], cfg.z_range[1], points)
    pts = np.stack([rho * np.cos(th), rho * np.sin(th), z, rng.uniform(0, 1, points)], axis=1)
    side = max(cfg.image_size, 64)
    return {
        "lidar": LidarFrame(pts.astype(np.float32), 0),
        "camera": ImageFrame(rng.integers(0, 256, (side, side), dtype=np.uint8), 0, "bayer_rggb8"),
        "radar": RadarFrame(rng.uniform(0, 1, (400, 3768)).astype(np.float32),
                            np.linspace(0, 2 * np.pi, 400, endpoint=False), 0),
    }


def _shape(out: object) -> dict[str, Any]:
    if isinstance(out, SparseTensor):
        return {"shape": [int(out.features.shape[1]), *map(int, out.spatial_shape)],
                "active_voxels": int(out.features.shape[0]), "batch": out.batch_size}
    if isinstance(out, tuple):
        return {"shape": [list(o.shape) for o in out if isinstance(o, torch.Tensor)]}
    if isinstance(out, torch.Tensor):
        return {"shape": list(out.shape)}
    return {"shape": None}


def _stages(model: UnLoc) -> dict[str, list[tuple[str, nn.Module]]]:
    lidar = model.lidar
    stages = {
        "lidar": [("point_mlp", lidar.point_mlp), ("voxelize (scatter-max)", lidar.voxelize),
                  ("CB", lidar.cb), *[(f"CBD{i + 1}", b) for i, b in enumerate(lidar.cbd)],
                  ("feature", lidar)],
    }
    for name in (Modality.CAMERA, Modality.RADAR):
        s = model.image_stream(name, name)  # the stream the dummy frame of that modality goes through
        items: list[tuple[str, nn.Module]] = []
        if s.radar_conv is not None:
            items.append(("conv 3x3 1->3", s.radar_conv))
        r = s.resnet
        items += [("resnet.conv1", r.conv1), ("resnet.maxpool", r.maxpool), ("resnet.layer1", r.layer1),
                  ("resnet.layer2", r.layer2), ("finetune", s.finetune), ("pos_enc", s.pos_enc),
                  ("linear (tokens)", s.linear), ("slot_attention", s.slots), ("mlp+norm (feature)", s.head)]
        stages[str(name)] = items
    reg = model.regression
    stages["regression"] = [("shared", reg.shared), ("translation head", reg.trans_head),
                            ("rotation head", reg.rot_head)]
    return stages


def describe(cfg: ModelConfig, points: int = 20000, sensors: SensorSet | None = None,
             own_cameras: tuple[str, ...] | None = None) -> dict[str, Any]:
    """{'config', 'streams': {stream: [{'stage', 'shape', 'params', ...}]}, 'params': {...}} for batch 1,
    of the network built for `sensors` (its cameras' own streams count in the camera parameters)."""
    torch.manual_seed(0)
    model = UnLoc(cfg, sensors, own_cameras).eval()
    pre = Preprocessor(cfg)
    frames = dummy_frames(cfg, points)
    stages = _stages(model)
    records: dict[str, list[dict[str, Any]]] = {k: [] for k in stages}
    hooks = []
    for stream, items in stages.items():
        for label, mod in items:
            def hook(_m: nn.Module, _i: object, out: object, stream: str = stream, label: str = label,
                     mod: nn.Module = mod) -> None:
                records[stream].append({"stage": label, **_shape(out), "params": count_parameters(mod)})
            hooks.append(mod.register_forward_hook(hook))
    batches = {s: pre.collate(s, [pre.prepare(s, f)]) for s, f in frames.items()}
    with torch.inference_mode():
        for sensor in batches:
            model({sensor: batches[sensor]})
    for h in hooks:
        h.remove()
    # the regression module ran once per stream; keep its first run
    records["regression"] = records["regression"][:3]
    return {
        "config": cfg.to_dict(),
        "input": {"lidar_points": points, "image": [3, cfg.image_size, cfg.image_size],
                  "radar": [1, cfg.radar_size, cfg.radar_size]},
        "streams": records,
        "params": {
            "lidar": count_parameters(model.lidar),
            "camera": sum(count_parameters(m) for m in model.camera_stream_modules()),
            "radar": count_parameters(model.radar), "modality_encoding": model.modality_encoding.numel(),
            "regression": count_parameters(model.regression), "total": count_parameters(model),
        },
    }
