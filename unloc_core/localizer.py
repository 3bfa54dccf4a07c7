"""Localizer: a checkpoint's network behind predict(frames) → fused and per-sensor poses."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from unloc_core.checkpoint import Checkpoint, load_checkpoint
from unloc_core.frames import Frame
from unloc_core.fusion import Fusion, choose_fusion
from unloc_core.geometry import logq_to_quat
from unloc_core.model import UnLoc
from unloc_core.normalize import PoseNormalizer
from unloc_core.place_map import PlaceMap
from unloc_core.preprocess import FRAME_MODALITY, Preprocessor, SensorInput, frame_modality
from unloc_core.sensors import SensorSet


@dataclass(frozen=True)
class PosePrediction:
    """A pose (T_world_vehicle), the time it is for and the frames it came from (sensor → frame time)."""

    position: np.ndarray
    orientation_xyzw: np.ndarray
    timestamp_ns: int
    sensors: dict[str, int]


@dataclass(frozen=True)
class Prediction:
    """The fused pose of the selected sensors and one pose per sensor."""

    fused: PosePrediction
    per_sensor: dict[str, PosePrediction]
    combination: str
    model_id: str
    latency_ms: float = 0.0
    extra: dict[str, object] = field(default_factory=dict)


def combination_name(sensors: Sequence[str], sensor_set: SensorSet | None = None) -> str:
    """'L1+C1+R': the sensors' short names (their names where they have none) joined in the given order."""
    return "+".join(sensor_set.short_name(s) if sensor_set is not None else s for s in sensors)


def resolve_device(device: str | torch.device) -> torch.device:
    """'auto' → cuda when available, else cpu."""
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


REFINE_MODES = ("auto", "none", "retrieval", "retrieval-turned")


def refine_mode(mode: str, place_map: PlaceMap | None, where: str = "checkpoint") -> str:
    """'none', 'retrieval' or 'retrieval-turned' for a requested mode: 'auto' is retrieval when the
    checkpoint has a place map; a retrieval mode without one is a ValueError naming `where`."""
    if mode not in REFINE_MODES:
        raise ValueError(f"unknown refinement {mode!r}; expected one of {', '.join(REFINE_MODES)}")
    if mode.startswith("retrieval") and place_map is None:
        raise ValueError(f"{where}: has no place map for --refine {mode} (train it with this unloc, "
                         "which stores one)")
    if mode == "auto":
        return "retrieval" if place_map is not None else "none"
    return mode


class Localizer:
    """Pose estimates from any non-empty subset of sensor frames: the paper's regression, or with
    `place_map` and refine 'retrieval' each sensor's pose from its nearest training frames."""

    def __init__(self, model: UnLoc, normalizer: PoseNormalizer, sensors: SensorSet, model_id: str,
                 device: str | torch.device = "auto", fusion: Fusion | None = None,
                 place_map: PlaceMap | None = None, refine: str = "none",
                 meta: Mapping[str, object] | None = None) -> None:
        self.device = resolve_device(device)
        self.meta = dict(meta or {})
        """The checkpoint's meta (its training files, the frame of their poses, ...)."""
        self.fusion = fusion or Fusion()
        self.model = model.to(self.device).eval()
        self.cfg = model.cfg
        self.normalizer = normalizer
        self.sensor_set = sensors
        self.sensors = sensors.names
        self.model_id = model_id
        self.preprocessor = Preprocessor(self.cfg)
        self.refine = refine_mode(refine, place_map, "model")
        # retrieval-turned also compares LiDAR and radar frames turned 180° (streets driven the other way)
        self.place_map = (PlaceMap(place_map.sensors, replace(place_map.settings, turned=True))
                          if place_map is not None and self.refine == "retrieval-turned" else place_map)

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str | torch.device = "auto", fusion: str = "auto",
                        refine: str = "auto", legacy: SensorSet | None = None) -> Localizer:
        """Load a checkpoint file; ValueError naming the file when it does not fit. `fusion`: 'auto'
        (weighted by the checkpoint's held-out errors when it has them), 'mean' or 'weighted';
        `refine`: 'auto' (retrieval when the checkpoint has a place map), 'none', 'retrieval' or
        'retrieval-turned'; `legacy`: the rig of checkpoints that name their sensors only."""
        ckpt: Checkpoint = load_checkpoint(path, legacy)
        mode = refine_mode(refine, ckpt.place_map, str(path))
        chosen = choose_fusion(fusion, ckpt.meta, ckpt.sensors, str(path), refined=mode != "none")
        return cls(ckpt.build_model(), ckpt.normalizer, ckpt.sensor_set, ckpt.model_id, device, chosen,
                   ckpt.place_map, mode, ckpt.meta)

    def load_resnet_weights(self, path: str | Path) -> int:
        """Load torchvision-named resnet152 weights into the image streams' ResNet prefix."""
        n = self.model.load_resnet_weights(path)
        self.model.to(self.device)
        return n

    def warm_up(self) -> Prediction:
        """Predict once from dummy frames (Oxford-like sizes) of every sensor of the model, so that the
        first real frame does not pay torch's and the preprocessor's first-call work."""
        from unloc_core.summary import dummy_frames

        kinds = dummy_frames(self.cfg)
        return self.predict({s: kinds[self.sensor_set.modality_of(s)] for s in self.sensors})

    def _select(self, frames: Mapping[str, Frame], sensors: Sequence[str] | str | None) -> list[str]:
        names = {self.sensor_set.resolve(k): k for k in frames}
        if sensors is None:
            chosen = list(names)
        else:
            items = sensors.split(",") if isinstance(sensors, str) else list(sensors)
            chosen = []
            for s in items:
                r = self.sensor_set.resolve(s)
                if r not in names:
                    raise ValueError(f"{r}: selected but no frame was given for it")
                if r not in chosen:
                    chosen.append(r)
        if not chosen:
            raise ValueError("empty sensor set: give at least one sensor frame")
        return chosen

    def prepare(self, frames: Mapping[str, Frame], sensors: Sequence[str] | str | None = None
                ) -> dict[str, SensorInput]:
        """Preprocess the selected frames (CPU work; can run apart from the network); ValueError for a frame
        that is not of its sensor's modality."""
        keys = {self.sensor_set.resolve(k): k for k in frames}
        out = {}
        for s in self._select(frames, sensors):
            frame, expected = frames[keys[s]], self.sensor_set.modality_of(s)
            if frame_modality(frame, s) is not expected:
                kind = next(k for k, m in FRAME_MODALITY.items() if m is expected)
                raise ValueError(f"{s}: expected a {kind.__name__}, got {type(frame).__name__}")
            out[s] = self.preprocessor.prepare(s, frame)
        return out

    def predict(self, frames: Mapping[str, Frame], sensors: Sequence[str] | str | None = None,
                pace: str | None = None) -> Prediction:
        """Poses from one set of frames; `sensors` picks a subset, `pace` times the fused pose."""
        return self.predict_batch([frames], sensors, pace)[0]

    def predict_batch(self, frame_sets: Sequence[Mapping[str, Frame]],
                      sensors: Sequence[str] | str | None = None,
                      pace: str | None = None) -> list[Prediction]:
        """Many frame sets at once; same-sensor inputs go through the network as one batch."""
        import time

        if not frame_sets:
            return []
        start = time.perf_counter()
        prepared = [self.prepare(fs, sensors) for fs in frame_sets]
        return self.predict_prepared(prepared, pace=pace, _start=start)

    def predict_prepared(self, prepared: Sequence[Mapping[str, SensorInput]], pace: str | None = None,
                         _start: float | None = None) -> list[Prediction]:
        """Predict from already preprocessed inputs (the scorer caches them)."""
        import time

        start = time.perf_counter() if _start is None else _start
        pace_name = self.sensor_set.resolve(pace) if pace is not None else None
        groups: dict[str, list[int]] = {}
        for i, inputs in enumerate(prepared):
            if not inputs:
                raise ValueError(f"empty sensor set in frame set {i}")
            if pace_name is not None and pace_name not in inputs:
                raise ValueError(f"{pace_name}: pacing sensor has no frame in frame set {i}")
            for s in inputs:
                groups.setdefault(s, []).append(i)
        results: dict[tuple[int, str], tuple[np.ndarray, np.ndarray]] = {}
        with torch.inference_mode():
            for s, idxs in groups.items():
                batch = self.preprocessor.collate(s, [prepared[i][s] for i in idxs]).to(self.device)
                if self.refine != "none" and self.place_map is not None:
                    pos, quat, _ = self.place_map.locate_batch(self.model, batch)
                else:
                    t_norm, logq = self.model({s: batch})[s]
                    pos = self.normalizer.denormalize(t_norm.double().cpu().numpy())
                    quat = logq_to_quat(logq.double().cpu().numpy())
                for row, i in enumerate(idxs):
                    results[(i, s)] = (pos[row], quat[row])
        latency = (time.perf_counter() - start) * 1000.0 / len(prepared)
        out = []
        for i, inputs in enumerate(prepared):
            per: dict[str, PosePrediction] = {}
            for s, inp in inputs.items():
                p, q = results[(i, s)]
                per[s] = PosePrediction(p, q, inp.timestamp_ns, {s: inp.timestamp_ns})
            names = list(inputs)
            newest = max(inp.timestamp_ns for inp in inputs.values())
            stamp = inputs[pace_name].timestamp_ns if pace_name else newest
            position, quat = self.fusion.fuse(names, np.stack([per[s].position for s in names]),
                                              np.stack([per[s].orientation_xyzw for s in names]))
            fused = PosePrediction(position, quat, int(stamp), {s: inputs[s].timestamp_ns for s in names})
            name = combination_name(names, self.sensor_set)
            out.append(Prediction(fused, per, name, self.model_id, latency))
        return out
