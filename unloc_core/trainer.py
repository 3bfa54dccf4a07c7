"""The training loop over prepared samples: Adam, seeded order, per-sensor loss sum, validation per sensor.

No I/O: the caller passes prepared inputs (from `Preprocessor.prepare`) with their ground truth and
stores `state_dict()` wherever it likes. The defaults are the paper's (Adam, lr 1e-4, weight decay 5e-4,
batch 6). Each batch sums `PoseLoss` over every sensor present in it (the paper's six-sensor sum, Eq. 4),
with one learned pair s_t, s_r shared by all sensors (Eq. 3 has one α and one β).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Collection, Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from unloc_core.geometry import logq_to_quat
from unloc_core.loss import PoseLoss
from unloc_core.metrics import pose_errors
from unloc_core.normalize import PoseNormalizer
from unloc_core.precision import PRECISIONS, Precision, StepLoss
from unloc_core.preprocess import Preprocessor, SensorInput, cylinder_features, point_rows
from unloc_core.sensors import Modality


@dataclass(frozen=True)
class TrainSettings:
    """Optimiser and loop settings; the defaults are the paper's."""

    batch_size: int = 6
    lr: float = 1e-4
    weight_decay: float = 5e-4
    seed: int = 0
    grad_clip: float | None = None
    # Adam step of the learned loss weights s_t, s_r; None = lr. At lr 1e-3 they move ~1e-3 per step,
    # far too slowly to leave their start values in a short run (docs/model.md, "Learning on ...").
    loss_weight_lr: float | None = None
    # Start values of the learned loss weights (s_t, s_r); DESIGN.md's are (0, -3).
    loss_init: tuple[float, float] = (0.0, -3.0)
    # Photometric jitter of camera images while training (another day's light on the same street).
    augment: bool = False
    # Gaussian σ (m) added to every LiDAR point's x, y, z while training, the voxels recomputed: without
    # it the LiDAR stream memorises which voxel each point fell in (docs/model.md, "Third round").
    point_jitter_m: float = 0.0
    # Forward passes per process and step: a step's rows split into this many parts whose gradients add
    # up (the same step as one pass, in less memory; batch statistics are those of each part).
    accumulate: int = 1
    # "fp32", "bf16" or "fp16": the autocast type of the network's forward pass (fp16 with loss scaling).
    precision: str = "fp32"
    # Batch norms use their running statistics while training (affine parameters still learn): a step
    # then does not depend on how its rows are split over processes and passes.
    frozen_batchnorm: bool = False
    # "constant" (the paper's) or "cosine": linear warm-up over `warmup_steps`, then a half cosine
    # from lr down to 0 at `total_steps` (short runs end converged instead of at full step noise).
    schedule: str = "constant"
    warmup_steps: int = 0
    total_steps: int = 0

    def __post_init__(self) -> None:
        if self.schedule not in SCHEDULES:
            raise ValueError(f"unknown learning-rate schedule {self.schedule!r} (use {', '.join(SCHEDULES)})")
        if self.schedule == "cosine" and self.total_steps < 1:
            raise ValueError("the cosine schedule needs total_steps >= 1")
        if self.accumulate < 1:
            raise ValueError(f"accumulate must be >= 1, got {self.accumulate}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"unknown precision {self.precision!r} (use {', '.join(PRECISIONS)})")
        if not (self.point_jitter_m >= 0 and math.isfinite(self.point_jitter_m)):
            raise ValueError(f"point jitter must be a distance >= 0 m, got {self.point_jitter_m}")

    def lr_factor(self, step: int) -> float:
        """The multiple of lr used for optimiser step `step` (0-based)."""
        if self.schedule == "constant":
            return 1.0
        if step < self.warmup_steps:
            return (step + 1) / self.warmup_steps
        span = max(1, self.total_steps - self.warmup_steps)
        done = min(1.0, (step - self.warmup_steps) / span)
        return 0.5 * (1.0 + math.cos(math.pi * done))


SCHEDULES = ("constant", "cosine")


@dataclass
class TrainSample:
    """One common-ground-truth group: prepared inputs per sensor and the shared pose (T_world_vehicle)."""

    inputs: dict[str, SensorInput]
    position: np.ndarray  # (3,)
    orientation: np.ndarray  # (4,) x, y, z, w


@dataclass
class EpochResult:
    """What one epoch did: mean training loss, throughput and the validation errors per sensor."""

    epoch: int
    loss: float
    samples: int
    seconds: float
    validation: dict[str, dict[str, float]] = field(default_factory=dict)

    @property
    def samples_per_s(self) -> float:
        """Training samples per second of this epoch."""
        return self.samples / self.seconds if self.seconds > 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form for the history kept in the checkpoint."""
        return {
            "epoch": self.epoch,
            "loss": self.loss,
            "samples": self.samples,
            "seconds": self.seconds,
            "validation": self.validation,
        }


class _Targets:
    """Normalised translations and log-quaternions of a sample list as tensors, built once."""

    def __init__(self, samples: Sequence[TrainSample], normalizer: PoseNormalizer) -> None:
        pos = np.stack([s.position for s in samples]).astype(np.float64)
        quat = np.stack([s.orientation for s in samples]).astype(np.float64)
        t, logq = normalizer.targets(pos, quat)
        self.t = torch.from_numpy(np.ascontiguousarray(t))
        self.logq = torch.from_numpy(np.ascontiguousarray(logq))


def error_summary(truth: Sequence[TrainSample], positions: np.ndarray, quats_xyzw: np.ndarray
                  ) -> dict[str, float]:
    """Count, mean and median translation (m) and rotation (deg) error of poses against the samples'."""
    err = pose_errors(np.stack([s.position for s in truth]), np.stack([s.orientation for s in truth]),
                      positions, quats_xyzw)
    return {
        "count": float(len(truth)),
        "t_mean_m": float(np.mean(err.translation_m)),
        "t_median_m": float(np.median(err.translation_m)),
        "r_mean_deg": float(np.mean(err.rotation_deg)),
        "r_median_deg": float(np.median(err.rotation_deg)),
    }


class Trainer:
    """Adam over the model and the loss weights; `train_epoch`, `validate`, `state_dict` for resuming."""

    def __init__(
        self,
        model: torch.nn.Module,
        preprocessor: Preprocessor,
        normalizer: PoseNormalizer,
        sensors: Sequence[str],
        settings: TrainSettings | None = None,
        device: str | torch.device = "cpu",
    ) -> None:
        self.model = model
        self.pre = preprocessor
        self.normalizer = normalizer
        self.sensors = list(sensors)
        self.settings = settings or TrainSettings()
        self.device = torch.device(device)
        self.loss_fn = PoseLoss(*self.settings.loss_init)
        self.model.to(self.device)
        self.loss_fn.to(self.device)
        # The learned loss weights s_t, s_r are not decayed towards zero.
        groups = [
            {
                "params": [p for p in self.model.parameters() if p.requires_grad],
                "weight_decay": self.settings.weight_decay,
            },
            {
                "params": list(self.loss_fn.parameters()),
                "weight_decay": 0.0,
                "lr": self.settings.loss_weight_lr or self.settings.lr,
            },
        ]
        self.optimizer = torch.optim.Adam(groups, lr=self.settings.lr)
        self._base_lrs = [g["lr"] for g in self.optimizer.param_groups]
        self.epoch = 0
        self.steps = 0
        self.skipped_rows = 0
        self.history: list[EpochResult] = []
        torch.manual_seed(self.settings.seed)
        self._targets_cache: tuple[int, _Targets] | None = None
        # One process of one; unloc_core.data_parallel makes it a rank of several (and `net` DDP).
        self.rank, self.world = 0, 1
        self.reduce_sum: Callable[[float], float] = float
        self.precision = Precision(self.settings.precision, self.device)
        self.net: torch.nn.Module = StepLoss(self.model, self.loss_fn, self.precision)
        # How the steps' inputs are produced ahead of the network: in line by default; the training
        # command runs them in a thread (collating, pinning and copying while the device computes).
        self.ahead: Callable[[Iterator[Any]], Iterable[Any]] = lambda steps: steps

    def _targets(self, samples: Sequence[TrainSample]) -> _Targets:
        if self._targets_cache is None or self._targets_cache[0] != id(samples):
            self._targets_cache = (id(samples), _Targets(samples, self.normalizer))
        return self._targets_cache[1]

    def _order(self, n: int, epoch: int) -> torch.Tensor:
        # The order depends on (seed, epoch) only, so a resumed run sees the batches an unbroken one would.
        gen = torch.Generator().manual_seed(self.settings.seed * 1_000_003 + epoch)
        return torch.randperm(n, generator=gen)

    def epoch_steps(self, samples: Sequence[TrainSample], epoch: int) -> list[list[int]]:
        """The rows of each optimiser step of an epoch, in seeded order.

        Groups of several sensors (the common-ground-truth samples): `batch_size` groups a step. Frames
        of one sensor each (every labelled frame with its own pose): every step takes `batch_size`
        frames of every sensor, so each sensor adds its loss to every step as in the six-sensor sum;
        the epoch ends when the sensor with the most frames has shown each once (the others cycle).
        """
        order = self._order(len(samples), epoch).tolist()
        bs = self.settings.batch_size
        if any(len(s.inputs) != 1 for s in samples):
            return [order[b0 : b0 + bs] for b0 in range(0, len(order), bs)]
        per: dict[str, list[int]] = {}
        for r in order:
            per.setdefault(next(iter(samples[r].inputs)), []).append(r)
        n_steps = math.ceil(max(len(v) for v in per.values()) / bs)
        steps = []
        for k in range(n_steps):
            rows: list[int] = []
            for frames in per.values():
                rows += [frames[(k * bs + j) % len(frames)] for j in range(min(bs, len(frames)))]
            steps.append(rows)
        return steps

    def _batch_inputs(
        self, samples: Sequence[TrainSample], rows: Sequence[int], min_rows: int = 1,
        random_subsets: bool = False, only: Collection[str] | None = None,
    ) -> dict[str, tuple[Any, list[int]]]:
        """{sensor: (SensorBatch on the device, positions in `rows` that have the sensor)} for the
        sensors (of `only` where given) with `min_rows` rows; `random_subsets` draws the LiDAR point
        subsets at random (training), each row's from a generator of (seed, epoch, row), so a sample's
        subset does not depend on the process or pass it falls in. Batches bound for a GPU are collated
        into pinned memory and copied without blocking."""
        out: dict[str, tuple[Any, list[int]]] = {}
        pin = self.device.type == "cuda"
        for sensor in self.sensors:
            if only is not None and sensor not in only:
                continue
            have = [k for k, r in enumerate(rows) if sensor in samples[r].inputs]
            if len(have) >= min_rows:
                gens = None
                if random_subsets:
                    base = (self.settings.seed * 1_000_003 + self.epoch) * 1_000_033
                    gens = [torch.Generator().manual_seed(base + rows[k]) for k in have]
                batch = self.pre.collate(sensor, [samples[rows[k]].inputs[sensor] for k in have], gens)
                if pin:
                    batch = replace(batch, tensors={k: v.pin_memory() for k, v in batch.tensors.items()})
                out[sensor] = (batch.to(self.device), have)
        return out

    def _jitter(self, batches: dict[str, tuple[Any, list[int]]], gen: torch.Generator) -> None:
        """Per-image gain (0.75–1.25) and offset (±0.25 std) on camera batches, drawn from `gen`."""
        for sensor, (batch, have) in batches.items():
            if batch.modality is not Modality.CAMERA:
                continue
            img = batch.tensors["image"]
            n = img.shape[0]
            gain = 0.75 + 0.5 * torch.rand(n, 1, 1, 1, generator=gen)
            offset = 0.5 * torch.rand(n, img.shape[1], 1, 1, generator=gen) - 0.25
            tensors = {**batch.tensors, "image": img * gain.to(img) + offset.to(img)}
            batches[sensor] = (replace(batch, tensors=tensors), have)

    def _jitter_points(self, batches: dict[str, tuple[Any, list[int]]], gen: torch.Generator) -> None:
        """Move every LiDAR point by N(0, σ²) per axis, drawn from `gen`, and re-partition the points."""
        sigma = self.settings.point_jitter_m
        for sensor, (batch, have) in batches.items():
            if batch.modality is not Modality.LIDAR:
                continue
            feats = batch.tensors["features"].cpu()
            noise = torch.randn(feats.shape[0], 3, generator=gen, dtype=torch.float64) * sigma
            points = point_rows(feats.numpy()).astype(np.float64)
            points[:, :3] += noise.numpy()
            new_feats, voxels = cylinder_features(points.astype(np.float32), self.pre.cfg)
            coords = batch.tensors["coords"].clone()
            coords[:, 1:] = torch.from_numpy(voxels).to(coords)
            features = torch.from_numpy(new_feats).to(self.device)
            tensors = {**batch.tensors, "features": features, "coords": coords}
            batches[sensor] = (replace(batch, tensors=tensors), have)

    def _present(self, samples: Sequence[TrainSample], rows: Sequence[int]) -> dict[str, int]:
        """{sensor: rows of this step that have it}, for the sensors with at least two (batch
        normalisation needs two rows: a sensor with one frame in a step sits that step out)."""
        counts = {s: sum(1 for r in rows if s in samples[r].inputs) for s in self.sensors}
        return {s: n for s, n in counts.items() if n >= 2}

    def _parts(self, rows: Sequence[int], samples: Sequence[TrainSample] | None = None,
               sensors: Collection[str] = ()) -> list[list[int]]:
        """This process's rows of a step (every world-th, from its rank) in `accumulate` forward passes.
        With batch statistics, a pass that would hold a single row of one of `sensors` is joined to its
        neighbour (a batch norm over one image's 1×1 map has no variance)."""
        mine = list(rows[self.rank :: self.world])
        size = max(1, math.ceil(len(mine) / self.settings.accumulate))
        parts = [mine[i : i + size] for i in range(0, len(mine), size)] or [[]]
        if samples is None or self.settings.frozen_batchnorm:
            return parts
        k = 0
        while k < len(parts) and len(parts) > 1:
            if any(sum(1 for r in parts[k] if s in samples[r].inputs) == 1 for s in sensors):
                j = k - 1 if k == len(parts) - 1 else k
                parts[j : j + 2] = [parts[j] + parts[j + 1]]
                k = max(0, j - 1)
            else:
                k += 1
        return parts

    def _step_inputs(self, samples: Sequence[TrainSample], targets: _Targets
                     ) -> Iterator[tuple[list[int], list[tuple[dict[str, Any], dict[str, Any]]]]]:
        """Each step's rows and its passes, ready for the network: (batches, targets with weights) on
        the device, augmented. Only this generator draws from the augmentation generator, in step
        order, so running it ahead in a thread (`ahead`) changes nothing."""
        aug_gen = torch.Generator().manual_seed(self.settings.seed * 1_000_003 + self.epoch + 500_000
                                                + 7919 * self.rank)
        for rows in self.epoch_steps(samples, self.epoch):
            counts = self._present(samples, rows)
            if not counts:
                yield rows, []
                continue
            parts = []
            for part in self._parts(rows, samples, counts):
                batches = self._batch_inputs(samples, part, random_subsets=True, only=counts)
                if self.settings.augment:
                    self._jitter(batches, aug_gen)
                if self.settings.point_jitter_m > 0:
                    self._jitter_points(batches, aug_gen)
                part_t = torch.as_tensor(part, dtype=torch.int64)
                wanted = {}
                for sensor, (_, have) in batches.items():
                    idx = part_t[have]
                    wanted[sensor] = (targets.t[idx].to(self.device, non_blocking=True),
                                      targets.logq[idx].to(self.device, non_blocking=True),
                                      len(have) * self.world / counts[sensor])
                parts.append(({s: b for s, (b, _) in batches.items()}, wanted))
            yield rows, parts

    def _step(self, parts: list[tuple[dict[str, Any], dict[str, Any]]]) -> float:
        """One optimiser step over its passes; the step's loss (summed over every process)."""
        self.optimizer.zero_grad(set_to_none=True)
        value = 0.0
        for batches, wanted in parts:
            loss = self.net(batches, wanted)
            self.precision.backward(loss)
            value += float(loss.detach()) / self.world
        value = self.reduce_sum(value)
        self.precision.unscale(self.optimizer)
        if self.settings.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.settings.grad_clip)
        factor = self.settings.lr_factor(self.steps)
        for group, base in zip(self.optimizer.param_groups, self._base_lrs, strict=True):
            group["lr"] = base * factor
        self.precision.step(self.optimizer)
        self.steps += 1
        if not math.isfinite(value):
            raise ValueError(f"epoch {self.epoch + 1}: loss became {value} (lower the learning rate)")
        return value

    def train_epoch(
        self, samples: Sequence[TrainSample], on_batch: Callable[[int, float], None] | None = None
    ) -> EpochResult:
        """One pass over the samples in seeded random order; on_batch(samples_done, loss) after each step.

        A step's loss is the same sum whether its rows run in one forward pass or are split over
        processes (`rank`, `world`) and `accumulate` passes: each part's loss of a sensor is weighted by
        its share of that sensor's rows, and the gradients add up (data-parallel gradients are averaged,
        so each part is weighted by `world` too)."""
        if not samples:
            raise ValueError("no training samples")
        targets = self._targets(samples)
        self.model.train()
        if self.settings.frozen_batchnorm:
            for module in self.model.modules():
                if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
                    module.eval()
        total, done = 0.0, 0
        start = time.monotonic()
        stream = self.ahead(self._step_inputs(samples, targets))
        try:
            for rows, parts in stream:
                if not parts:
                    self.skipped_rows += len(rows)
                    continue
                value = self._step(parts)
                total += value * len(rows)
                done += len(rows)
                if on_batch is not None:
                    on_batch(len(rows), value)
        finally:
            close = getattr(stream, "close", None)
            if close is not None:
                close()
        self.epoch += 1
        result = EpochResult(self.epoch, total / max(done, 1), done, time.monotonic() - start)
        self.history.append(result)
        return result

    @torch.no_grad()
    def _outputs(self, samples: Sequence[TrainSample], sensor: str
                 ) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
        """The network's normalised translations and log-quaternions of one sensor (eval mode), the rows."""
        self.model.eval()
        rows = [i for i, s in enumerate(samples) if sensor in s.inputs]
        t_out: list[torch.Tensor] = []
        q_out: list[torch.Tensor] = []
        bs = max(self.settings.batch_size, 8)
        for b0 in range(0, len(rows), bs):
            chunk = rows[b0 : b0 + bs]
            batch = self.pre.collate(sensor, [samples[r].inputs[sensor] for r in chunk]).to(self.device)
            t_pred, q_pred = self.model({sensor: batch})[sensor]
            t_out.append(t_pred.float())
            q_out.append(q_pred.float())
        if not rows:
            return torch.zeros(0, 3), torch.zeros(0, 3), rows
        return torch.cat(t_out), torch.cat(q_out), rows

    def predict(
        self, samples: Sequence[TrainSample], sensor: str
    ) -> tuple[np.ndarray, np.ndarray, list[int]]:
        """Positions (N, 3) and quaternions (N, 4) of one sensor where the samples have it; the rows."""
        t_pred, q_pred, rows = self._outputs(samples, sensor)
        if not rows:
            return np.zeros((0, 3)), np.zeros((0, 4)), rows
        pos = self.normalizer.denormalize(t_pred.double().cpu().numpy())
        quat = logq_to_quat(q_pred.double().cpu().numpy()).reshape(-1, 4)
        return pos.reshape(-1, 3), quat, rows

    def validate(self, samples: Sequence[TrainSample]) -> dict[str, dict[str, float]]:
        """Mean and median translation (m) and rotation (deg) error per sensor on held-out samples."""
        return self.validate_with_loss(samples)[0]

    @torch.no_grad()
    def validate_with_loss(self, samples: Sequence[TrainSample]) -> tuple[dict[str, dict[str, float]], float]:
        """`validate`'s errors per sensor and the training loss of the held-out samples (the sum over
        sensors of each one's loss over all its samples), from one pass of the network."""
        out: dict[str, dict[str, float]] = {}
        targets = _Targets(samples, self.normalizer) if samples else None
        loss = 0.0
        for sensor in self.sensors:
            t_pred, q_pred, rows = self._outputs(samples, sensor)
            if not rows or targets is None:
                continue
            idx = torch.as_tensor(rows)
            loss += float(self.loss_fn(t_pred, q_pred, targets.t[idx].to(self.device),
                                       targets.logq[idx].to(self.device)))
            pos = self.normalizer.denormalize(t_pred.double().cpu().numpy()).reshape(-1, 3)
            quat = logq_to_quat(q_pred.double().cpu().numpy()).reshape(-1, 4)
            out[sensor] = error_summary([samples[r] for r in rows], pos, quat)
        if self.history:
            self.history[-1].validation = out
        return out, loss

    def state_dict(self) -> dict[str, Any]:
        """Everything a resumed run needs beyond the model weights: optimiser, loss weights, epoch, RNG."""
        return {
            "optimizer": self.optimizer.state_dict(),
            "loss": self.loss_fn.state_dict(),
            "epoch": self.epoch,
            "steps": self.steps,
            "history": [h.to_dict() for h in self.history],
            "torch_rng": torch.get_rng_state(),
            "grad_scaler": self.precision.state_dict(),
            "settings": {
                "batch_size": self.settings.batch_size,
                "lr": self.settings.lr,
                "weight_decay": self.settings.weight_decay,
                "seed": self.settings.seed,
                "loss_weight_lr": self.settings.loss_weight_lr,
                "loss_init": list(self.settings.loss_init),
                "augment": self.settings.augment,
                "point_jitter_m": self.settings.point_jitter_m,
                "schedule": self.settings.schedule,
                "warmup_steps": self.settings.warmup_steps,
                "total_steps": self.settings.total_steps,
            },
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a `state_dict()`; the model weights are loaded by the caller."""
        stored = state.get("settings", {})
        if "seed" in stored:  # the sample order of the remaining epochs follows the original seed
            self.settings = replace(self.settings, seed=int(stored["seed"]))
        self.optimizer.load_state_dict(state["optimizer"])
        self.loss_fn.load_state_dict(state["loss"])
        self.epoch = int(state["epoch"])
        self.steps = int(state.get("steps", 0))
        self.history = [
            EpochResult(h["epoch"], h["loss"], h["samples"], h["seconds"], h.get("validation", {}))
            for h in state.get("history", [])
        ]
        torch.set_rng_state(state["torch_rng"])
        self.precision.load_state_dict(state.get("grad_scaler") or {})
