"""Checkpoints: format version, model config, weights, pose normaliser, sensor set and free metadata."""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from unloc_core.config import LEGACY_PREPROCESS, ModelConfig
from unloc_core.model import UnLoc
from unloc_core.normalize import PoseNormalizer
from unloc_core.place_map import PlaceMap
from unloc_core.sensors import SensorSet

FORMAT = "unloc-checkpoint"
FORMAT_VERSION = 3
# Version 1 had no place map and no preprocessing fields for the LiDAR frame, the point selection or the
# radar scaling: such checkpoints load with the preprocessing they were trained with. Versions 1 and 2
# list sensor names without their modality: they load with the rig they were trained on (`legacy`).
READABLE_VERSIONS = (1, 2, 3)


def weights_id(state_dict: dict[str, torch.Tensor]) -> str:
    """'sha256:' + 16 hex digits of the weights (names, shapes, bytes in name order)."""
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name].detach().cpu().contiguous()
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(str(t.dtype).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return "sha256:" + h.hexdigest()[:16]


@dataclass
class Checkpoint:
    """A loaded checkpoint; build_model() gives the network with its weights."""

    config: ModelConfig
    state_dict: dict[str, torch.Tensor]
    normalizer: PoseNormalizer
    sensor_set: SensorSet
    meta: dict[str, Any] = field(default_factory=dict)
    version: int = FORMAT_VERSION
    path: str = ""
    place_map: PlaceMap | None = None
    camera_streams: tuple[str, ...] | None = None
    """The cameras with a stream of their own (None: as the config gives them for the sensor set)."""

    @property
    def sensors(self) -> tuple[str, ...]:
        """The names of the sensors the model was trained on, in order."""
        return self.sensor_set.names

    @property
    def model_id(self) -> str:
        """Content id of the weights, for PoseEstimate.model_id."""
        return weights_id(self.state_dict)

    def build_model(self) -> UnLoc:
        """UnLoc(config) with the stored weights; ValueError when they do not fit the config."""
        model = UnLoc(self.config, self.sensor_set, self.camera_streams)
        try:
            model.load_state_dict(self.state_dict, strict=True)
        except RuntimeError as exc:
            first = str(exc).strip().splitlines()
            detail = " ".join(line.strip() for line in first[:2])
            where = self.path or "checkpoint"
            raise ValueError(f"{where}: weights do not match its config: {detail[:300]}") from None
        return model


def save_checkpoint(path: str | Path, model: UnLoc, normalizer: PoseNormalizer,
                    sensors: SensorSet, meta: dict[str, Any] | None = None,
                    place_map: PlaceMap | None = None) -> str:
    """Write the checkpoint atomically (temporary file then rename); returns its model_id."""
    p = Path(path)
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    obj = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "config": model.cfg.to_dict(),
        # By name: a model fine-tuned on fewer sensors keeps the camera streams it was built with.
        "camera_streams": list(model.cameras),
        "state_dict": state,
        "normalizer": normalizer.to_dict(),
        "sensors": list(sensors.names),
        "sensor_set": sensors.to_dict(),
        "meta": dict(meta or {}),
    }
    if place_map is not None:
        obj["place_map"] = place_map.to_state()
    tmp = p.with_name(p.name + ".partial")
    try:
        torch.save(obj, tmp)
        os.replace(tmp, p)
    finally:
        if tmp.exists():
            tmp.unlink()
    return weights_id(state)


def load_checkpoint(path: str | Path, legacy: SensorSet | None = None) -> Checkpoint:
    """Read and check a checkpoint; ValueError naming the file and what is wrong. `legacy`: the sensor
    set (the rig) that checkpoints of versions 1 and 2 were trained with, which name sensors only."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: no such checkpoint file")
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"{p}: not a readable torch checkpoint ({type(exc).__name__})") from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise ValueError(f"{p}: not an unloc checkpoint (no format {FORMAT!r})")
    version = obj.get("version")
    if version not in READABLE_VERSIONS:
        raise ValueError(f"{p}: checkpoint format version {version}, this unloc reads "
                         f"{', '.join(map(str, READABLE_VERSIONS))}")
    for key in ("config", "state_dict", "normalizer", "sensors"):
        if key not in obj:
            raise ValueError(f"{p}: checkpoint lacks {key!r}")
    config = obj["config"]
    if version == 1 and isinstance(config, dict):
        config = {**LEGACY_PREPROCESS, **config}
    try:
        cfg = ModelConfig.from_dict(config)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{p}: bad model config: {exc}") from None
    try:
        sensors = _sensor_set(obj, version, legacy)
        normalizer = PoseNormalizer.from_dict(obj["normalizer"])
    except ValueError as exc:
        raise ValueError(f"{p}: {exc}") from None
    meta = dict(obj.get("meta") or {})
    place_map = PlaceMap.from_state(obj["place_map"], str(p)) if obj.get("place_map") is not None else None
    own = obj.get("camera_streams")
    if own is not None and (not isinstance(own, list) or not all(isinstance(n, str) for n in own)):
        raise ValueError(f"{p}: 'camera_streams' is not a list of camera names")
    return Checkpoint(cfg, obj["state_dict"], normalizer, sensors, meta, version, str(p), place_map,
                      tuple(own) if own is not None else None)


def _sensor_set(obj: dict[str, Any], version: int, legacy: SensorSet | None) -> SensorSet:
    names = obj["sensors"]
    if not isinstance(names, list | tuple) or not all(isinstance(n, str) for n in names):
        raise ValueError("'sensors' is not a list of names")
    if version >= 3:
        stored = SensorSet.from_dict(obj.get("sensor_set"))
        if stored.names != tuple(names):
            raise ValueError(f"'sensors' ({', '.join(names)}) and 'sensor_set' ({', '.join(stored)}) differ")
        return stored
    if legacy is None:
        raise ValueError(f"checkpoint format version {version} names its sensors without their modality; "
                         "give the sensor set it was trained with (legacy=; unloc_stream.load_checkpoint "
                         "and the commands give the default rig's)")
    return legacy.subset(names)
