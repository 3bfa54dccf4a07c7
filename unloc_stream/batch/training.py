"""Training as a library call: `train(TrainSettings(...))` prepares the samples, runs the epochs and writes
the checkpoint after every one, with the epoch's losses and errors as CKPT.metrics.csv and TensorBoard events
in CKPT.tensorboard/ (unloc_stream.batch.train_metrics); under torchrun each process trains its share of
every step (unloc_stream.batch.train_scale). `unloc train` only maps its arguments onto the settings.

`TrainSettings` owns the defaults and the checks of every option (the paper's Adam lr 1e-4, weight decay
5e-4, batch 6, 40 epochs). The loop's own settings (unloc_core.trainer.TrainSettings) are built from it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import MISSING, asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from unloc_stream.errors import ConfigError, InputError, OutputError, os_reason

if TYPE_CHECKING:
    from collections.abc import Iterator

    import torch

    from unloc_core.checkpoint import Checkpoint
    from unloc_core.config import ModelConfig
    from unloc_core.place_map import PlaceMap
    from unloc_core.preprocess import SensorBatch
    from unloc_core.sensors import SensorSet
    from unloc_core.trainer import Trainer, TrainSample
    from unloc_stream.batch.train_scale import TrainWorld

STATE_SUFFIX = ".train-state.pt"
"""The optimiser's state beside the checkpoint (`model.pt.train-state.pt`), for --resume."""

RUN_OPTIONS = ("batch_size", "lr", "weight_decay", "seed", "loss_weight_lr", "loss_init", "schedule",
               "warmup_epochs", "augment", "point_jitter", "holdout_every", "frames")
"""The settings that shape a run: stored in its checkpoint, so that a resume continues the same run."""


def parse_loss_init(text: str) -> tuple[float, float]:
    """`S_T,S_R` as two finite numbers; ConfigError otherwise."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 2 or not all(math.isfinite(v) for v in values):
        raise ConfigError(f"--loss-init must be two numbers S_T,S_R, got {text!r}")
    return values[0], values[1]


@dataclass(frozen=True)
class TrainSettings:
    """Everything one training run takes; built by `unloc train` or by a caller. Invalid values raise
    ConfigError naming the option, before anything is read."""

    files: tuple[Path, ...]
    """Converted drives (MCAP) to train on."""
    output: Path
    """The checkpoint to write."""
    preset: Literal["small", "paper"] | None = None
    """Model size (None: small; with init/resume the checkpoint's)."""
    config: Path | None = None
    """A JSON object of ModelConfig fields overriding the preset."""
    sensors: str | None = None
    """Comma-separated sensor names or short names (None: every sensor in the files)."""
    epochs: int = 40
    val: tuple[Path, ...] = ()
    """Validation drives; without them every holdout_every-th sample is held out."""
    holdout_every: int = 10
    frames: Literal["all", "samples"] = "all"
    """all: every labelled frame with its own pose; samples: the common-ground-truth groups only."""
    no_map: bool = False
    """Store no place map for the retrieval refinement."""
    batch_size: int = 6
    lr: float = 1e-4
    weight_decay: float = 5e-4
    loss_init: str = "0,-3"
    """Start values S_T,S_R of the learned loss weights."""
    schedule: Literal["constant", "cosine"] = "constant"
    warmup_epochs: float = 1.0
    augment: bool = False
    point_jitter: float = 0.0
    """Gaussian σ in metres added to every LiDAR point while training."""
    loss_weight_lr: float | None = None
    seed: int = 0
    resume: bool = False
    init: Path | None = None
    """Start from this checkpoint's weights (fine-tune)."""
    device: str = "auto"
    threads: int | None = None
    workers: int | None = None
    cache_dir: Path | None = None
    no_cache: bool = False
    force: bool = False
    quiet: bool = False
    precision: Literal["fp32", "bf16", "fp16"] = "fp32"
    """Autocast type of the forward pass (fp16 with loss scaling)."""
    accumulate: int = 1
    """Forward passes per step whose gradients add up (about 1/K of the memory; batch_size stays the
    samples per step)."""
    batch_norm: Literal["auto", "local", "sync", "frozen"] = "auto"
    """Batch statistics under torchrun or accumulate: sync (the whole step; GPUs), local (each process's
    part), frozen (running statistics); auto: sync on GPUs, local on the CPU."""
    compile: bool = False
    """torch.compile the image streams (the LiDAR stream's sparse shapes stay eager)."""
    extra_meta: dict[str, object] = field(default_factory=dict, compare=False)
    """More entries for the checkpoint's meta (a caller's own record of the run)."""

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "files", tuple(Path(f) for f in self.files))
        set_(self, "val", tuple(Path(f) for f in self.val or ()))
        set_(self, "output", Path(self.output))
        for name in ("config", "init", "cache_dir"):
            if getattr(self, name) is not None:
                set_(self, name, Path(getattr(self, name)))
        if self.sensors is not None and not isinstance(self.sensors, str):
            set_(self, "sensors", ",".join(self.sensors))
        self._check()

    def _check(self) -> None:
        if not self.files:
            raise ConfigError("no training files given")
        if self.preset not in (None, "small", "paper"):
            raise ConfigError(f"--preset {self.preset}: use small or paper")
        if self.frames not in ("all", "samples"):
            raise ConfigError(f"--frames {self.frames}: use all or samples")
        if self.schedule not in ("constant", "cosine"):
            raise ConfigError(f"--schedule {self.schedule}: use constant or cosine")
        if self.epochs < 1:
            raise ConfigError(f"--epochs {self.epochs}: must be >= 1")
        if self.batch_size < 2:  # batch norm needs two samples: every step of a batch of one is skipped
            raise ConfigError(f"--batch-size {self.batch_size}: must be >= 2 (the batch norms need two "
                              "samples)")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ConfigError(f"--lr {self.lr}: must be a finite number > 0")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ConfigError(f"--weight-decay {self.weight_decay}: must be a finite number >= 0")
        if self.holdout_every < 0 or self.holdout_every == 1:
            raise ConfigError(f"--holdout-every {self.holdout_every}: must be 0 (no holdout) or >= 2 (every "
                              "K-th sample; 1 would hold out every sample)")
        if self.threads is not None and self.threads < 1:
            raise ConfigError(f"--threads {self.threads}: must be >= 1")
        if self.workers is not None and self.workers < 0:
            raise ConfigError(f"--workers {self.workers}: must be >= 0 (0: decode in this process)")
        if self.sensors is not None and not self.sensors.strip(" ,"):
            raise ConfigError("--sensors: empty (give sensor names, e.g. L1,C1,R, or leave it out for all)")
        if not (self.warmup_epochs >= 0 and math.isfinite(self.warmup_epochs)):
            raise ConfigError(f"--warmup-epochs {self.warmup_epochs}: must be a number >= 0")
        parse_loss_init(self.loss_init)
        if self.loss_weight_lr is not None and not self.loss_weight_lr > 0:
            raise ConfigError(f"--loss-weight-lr must be positive, got {self.loss_weight_lr}")
        if not (self.point_jitter >= 0 and math.isfinite(self.point_jitter)):
            raise ConfigError(f"--point-jitter must be a distance >= 0 m, got {self.point_jitter}")
        if self.precision not in ("fp32", "bf16", "fp16"):
            raise ConfigError(f"--precision {self.precision}: use fp32, bf16 or fp16")
        if self.batch_norm not in ("auto", "local", "sync", "frozen"):
            raise ConfigError(f"--batch-norm {self.batch_norm}: use auto, local, sync or frozen")
        if self.accumulate < 1:
            raise ConfigError(f"--accumulate {self.accumulate}: must be >= 1")
        if self.accumulate > self.batch_size:
            raise ConfigError(f"--accumulate {self.accumulate}: more passes than --batch-size "
                              f"{self.batch_size} samples per step")
        if self.resume and self.init:
            raise ConfigError("--resume continues -o CKPT; --init starts from another checkpoint: "
                              "give one of them")

    @property
    def state_path(self) -> Path:
        """The train state beside the checkpoint."""
        return self.output.with_name(self.output.name + STATE_SUFFIX)

    def run_options(self) -> dict[str, object]:
        """This run's shaping options and its files (by name), for the checkpoint's meta."""
        return {**{key: getattr(self, key) for key in RUN_OPTIONS},
                "files": [f.name for f in self.files], "val": [f.name for f in self.val]}

    def record(self) -> dict[str, object]:
        """`asdict(self)` with paths as text: what the checkpoint records of how it was made."""
        return {k: (str(v) if isinstance(v, Path) else [str(p) for p in v] if isinstance(v, tuple) else v)
                for k, v in asdict(self).items() if k != "extra_meta"}


DEFAULTS: dict[str, object] = {f.name: f.default for f in fields(TrainSettings) if f.default is not MISSING}
"""Each setting's default (the CLI shows these; a resume adopts the run's value of a setting left at it)."""


def adopt_run_options(settings: TrainSettings, stored: dict[str, object] | None, ckpt: Path) -> TrainSettings:
    """A resume continues the run as it was started: a setting left at its default takes the run's
    value; one given with another value, or other files, is refused (one line naming each)."""
    if not stored:  # a checkpoint from before the options were stored: nothing to hold the run to
        return settings
    adopted: dict[str, object] = {}
    changed = []
    for key in RUN_OPTIONS:
        if key not in stored:
            continue
        given, was = getattr(settings, key), stored[key]
        if given == DEFAULTS[key]:
            adopted[key] = was
        elif given != was:
            changed.append(f"--{key.replace('_', '-')} {given} (the run's: {was})")
    for key, flag in (("files", "training files"), ("val", "--val files")):
        now = [f.name for f in getattr(settings, key)]
        if key in stored and now != stored[key]:
            was = " ".join(stored[key]) or "(none)"  # type: ignore[arg-type]
            changed.append(f"{flag} {' '.join(now) or '(none)'} (the run's: {was})")
    if changed:
        raise ConfigError(f"--resume: {ckpt} continues the run it was started as; it differs in "
                          f"{'; '.join(changed)}; give the run's options, or train anew with --force")
    return replace(settings, **adopted)


def val_text(val: dict[str, dict[str, float]]) -> str:
    """Per-sensor validation errors on one line: `L1 1.23 m 2.34° | C1 ...`."""
    from unloc_stream.rig import default_sensors

    short = default_sensors().short_name
    return " | ".join(f"{short(s)} {v['t_mean_m']:.2f} m {v['r_mean_deg']:.2f}°" for s, v in val.items())


def custom_config(path: Path, base: ModelConfig) -> ModelConfig:
    """The preset with the fields of a JSON file replaced; ConfigError naming the file on a bad field."""
    import json

    from unloc_core.config import ModelConfig

    try:
        changes = json.loads(path.read_text())
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    if not isinstance(changes, dict):
        raise ConfigError(f"{path}: expected a JSON object of ModelConfig fields")
    data = base.to_dict()
    unknown = sorted(set(changes) - set(data))
    if unknown:
        raise ConfigError(f"{path}: unknown ModelConfig field(s) {', '.join(unknown)}")
    data.update(changes)
    data["name"] = str(changes.get("name", f"{base.name}-custom"))
    try:
        return ModelConfig.from_dict(data)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{path}: {exc}") from None


def _check_paths(s: TrainSettings) -> None:
    """The files exist, none is given twice, the output overwrites no input and may be written."""
    from unloc_stream.device import check_device
    from unloc_stream.mcap.writer import check_writable_dir, refuse_existing

    for f in [*s.files, *s.val]:
        if not f.is_file():
            raise InputError(f"{f}: no such file")
    named = [f.resolve() for f in [*s.files, *s.val]]
    twice = next((f for i, f in enumerate(named) if f in named[:i]), None)
    if twice is not None:
        raise ConfigError(f"{twice}: given twice (its samples would count twice, or be both trained on and "
                          f"validated against)")
    if s.output.resolve() in named:
        raise ConfigError(f"{s.output}: the output would overwrite an input")
    check_writable_dir(s.output)
    refuse_existing(s.output, s.resume or s.force, ", or --resume to continue it")
    check_device(s.device)


def _start(s: TrainSettings) -> tuple[TrainSettings, Checkpoint | None, ModelConfig]:
    """The checkpoint a run starts from (resume or init) with the settings a resume holds to, and the
    model's configuration."""
    from unloc_core.config import preset
    from unloc_stream.rig import load_checkpoint as read_checkpoint

    base = None
    if s.resume or s.init:
        src = s.output if s.resume else s.init
        assert src is not None
        if s.resume and not (src.is_file() and s.state_path.is_file()):
            raise InputError(f"{src}: nothing to resume (need {src} and {s.state_path.name})")
        try:
            base = read_checkpoint(src)
        except ValueError as exc:
            raise InputError(str(exc)) from None
        cfg = base.config
        if s.preset and not cfg.name.startswith(s.preset):
            raise ConfigError(f"--preset {s.preset} but {src} holds a {cfg.name} model")
        if s.resume:
            s = adopt_run_options(s, base.meta.get("run_options"), src)
    else:
        cfg = preset(s.preset or "small")
    if s.config is not None:
        if base is not None:
            raise ConfigError("--config sets the size of a new model; it cannot change that of "
                              "--init/--resume")
        cfg = custom_config(s.config, cfg)
    return s, base, cfg


def _sensors(s: TrainSettings, base: Checkpoint | None) -> SensorSet:
    """The sensors to train, with their modalities from the training files' rigs: as given, the resumed
    run's, or every sensor in the training files."""
    from unloc_stream.batch.samples import available_sensors, read_samples
    from unloc_stream.batch.scoring import sensor_order
    from unloc_stream.rig import rig_of_files

    if s.resume and base is not None and not s.sensors:
        return base.sensor_set
    rig = rig_of_files(s.files).sensor_set()
    try:
        if s.sensors:
            return rig.subset(s.sensors)
        found: set[str] = set()
        for f in s.files:
            found.update(available_sensors(read_samples(f)))
        return rig.subset(sensor_order(found, rig))
    except ValueError as exc:
        raise ConfigError(f"--sensors: {exc}") from None


def _cache_dir(s: TrainSettings) -> Path | None:
    """The prepared-input cache to use (None: no cache); ConfigError for one that cannot be used."""
    import os

    from unloc_stream.batch.samples import default_cache_dir

    if s.no_cache:
        return None
    if s.cache_dir is not None:
        try:
            s.cache_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"--cache-dir {s.cache_dir}: cannot use it: {exc.strerror}") from None
        if not os.access(s.cache_dir, os.W_OK | os.X_OK):
            raise ConfigError(f"--cache-dir {s.cache_dir}: cannot use it: not writable")
    return s.cache_dir or default_cache_dir()


def _prepare_samples(s: TrainSettings, cfg: ModelConfig, sensors: list[str], cache_dir: Path | None,
                     world: TrainWorld) -> tuple[list[TrainSample], list[TrainSample]]:
    """Decode and preprocess the files once (or take them from the cache; under torchrun rank 0 fills it
    first): the training samples and the validation samples (the --val files, else every holdout_every-th
    sample; the --val files on rank 0 only, which validates)."""
    from unloc_core.preprocess import preprocess_id
    from unloc_core.trainer import TrainSample
    from unloc_stream.batch.samples import PrepareFactory, default_workers, load_prepared
    from unloc_stream.progress import Progress

    workers = default_workers() if s.workers is None else max(0, s.workers)
    factory = PrepareFactory(cfg.to_dict())
    prep_id = preprocess_id(cfg)

    def prepare(files: tuple[Path, ...], label: str, kind: str) -> list[list[TrainSample]]:
        out = []
        for f in files:
            title = f"{label} {f.name}: decode + preprocess"
            with Progress(title, unit="frames", enabled=not s.quiet) as bar:
                groups, inputs, hit = load_prepared(f, sensors, factory, prep_id, cache_dir, workers, bar,
                                                    kind=kind)
            if hit:
                print(f"{f.name}: {len(groups)} samples from the prepared-input cache")
            out.append(
                [TrainSample(x, g.position, g.orientation) for g, x in zip(groups, inputs, strict=True) if x]
            )
        return out

    with world.cache_filled_by_rank0(cache_dir is not None):
        train_sets = prepare(s.files, "train", "frames" if s.frames == "all" else "samples")
        val_sets = prepare(s.val, "val", "samples") if s.val and world.main else []
    val: list[TrainSample] = []
    if s.val:
        train = [x for part in train_sets for x in part]
        val = [x for part in val_sets for x in part]
    elif s.holdout_every > 1:
        train = []
        for part in train_sets:
            for i, x in enumerate(part):
                (val if i % s.holdout_every == s.holdout_every - 1 else train).append(x)
    else:
        train = [x for part in train_sets for x in part]
    if not train:
        raise InputError("no training samples with any of the sensors " + ", ".join(sensors))
    return train, val


def _load_state(s: TrainSettings, trainer: Trainer, device: torch.device, base: Checkpoint | None) -> None:
    """The optimiser's state of a resumed run; InputError for a state file that is not plain tensors or
    does not fit, or one a save cut short."""
    import pickle
    import warnings

    import torch

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch's note on the pickle protocol of the file
            state = torch.load(s.state_path, map_location=device, weights_only=True)
    except pickle.UnpicklingError:
        raise InputError(f"{s.state_path}: cannot resume from it: it holds objects other than tensors and "
                         "plain values, which could run code when loaded; refused") from None
    except Exception as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise InputError(f"{s.state_path}: cannot resume from it ({type(exc).__name__}: {first})") from None
    try:
        trainer.load_state_dict(state)
    except Exception as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise InputError(f"{s.state_path}: cannot resume from it ({type(exc).__name__}: {first})") from None
    saved = base.meta.get("epochs") if base is not None else None
    if saved is not None and int(saved) != trainer.epoch:  # killed between the two saves
        raise InputError(f"{s.output}: holds epoch {saved} but {s.state_path.name} epoch "
                         f"{trainer.epoch} (a save was cut short); resume is not possible, train anew "
                         "with --force")


def build_place_map_with_errors(trainer: Trainer, train: list[TrainSample], val: list[TrainSample],
                                quiet: bool) -> tuple[PlaceMap, dict[str, dict[str, float]]]:
    """The retrieval refinement's map of every training frame, and its errors on the validation samples
    (per sensor, as the trainer's validation gives them; the fusion of refined poses weighs by them)."""
    import time

    import numpy as np
    import torch

    from unloc_core.place_map import build_place_map
    from unloc_core.trainer import error_summary

    started = time.monotonic()
    pre, model = trainer.pre, trainer.model

    def chunks(samples: list[TrainSample], sensor: str) -> Iterator[tuple[SensorBatch, list[TrainSample]]]:
        rows = [x for x in samples if sensor in x.inputs]
        for b0 in range(0, len(rows), 32):
            chunk = rows[b0 : b0 + 32]
            yield pre.collate(sensor, [x.inputs[sensor] for x in chunk]).to(trainer.device), chunk

    place_map = build_place_map(model, {
        sensor: ((batch, np.stack([x.position for x in chunk]), np.stack([x.orientation for x in chunk]))
                 for batch, chunk in chunks(train, sensor))
        for sensor in trainer.sensors})
    errors: dict[str, dict[str, float]] = {}
    with torch.no_grad():
        for sensor in place_map.sensors:
            located = [(place_map.locate_batch(model, batch), chunk) for batch, chunk in chunks(val, sensor)]
            if located:
                errors[sensor] = error_summary([x for _, chunk in located for x in chunk],
                                               np.concatenate([p for (p, _, _), _ in located]),
                                               np.concatenate([q for (_, q, _), _ in located]))
    frames = sum(len(p.descriptors) for p in place_map.sensors.values())
    took = time.monotonic() - started
    line = f"place map: {frames} frames of {len(place_map.sensors)} sensors in {took:.1f} s"
    if errors and not quiet:
        line += " | val " + val_text(errors)
    print(line, flush=True)
    return place_map, errors


def _build_trainer(s: TrainSettings, cfg: ModelConfig, base: Checkpoint | None, sensors: SensorSet,
                   train_samples: list[TrainSample], device: torch.device) -> tuple[Trainer, int]:
    """The model (new or the checkpoint's), its pose normaliser and the loop; also the samples one epoch
    steps through (for the progress bar)."""
    import numpy as np
    import torch

    from unloc_core.model import UnLoc
    from unloc_core.normalize import PoseNormalizer
    from unloc_core.preprocess import Preprocessor
    from unloc_core.trainer import Trainer
    from unloc_core.trainer import TrainSettings as LoopSettings

    if s.resume and base is not None:
        normalizer = base.normalizer
    else:
        normalizer = PoseNormalizer.fit(np.stack([x.position for x in train_samples]))
    torch.manual_seed(s.seed)
    model = base.build_model() if base is not None else UnLoc(cfg, sensors)
    loop = LoopSettings(s.batch_size, s.lr, s.weight_decay, s.seed, loss_weight_lr=s.loss_weight_lr,
                        loss_init=parse_loss_init(s.loss_init), augment=s.augment,
                        point_jitter_m=s.point_jitter, accumulate=s.accumulate, precision=s.precision,
                        frozen_batchnorm=s.batch_norm == "frozen")
    trainer = Trainer(model, Preprocessor(cfg), normalizer, list(sensors), loop, device)
    first_epoch = trainer.epoch_steps(train_samples, 0)
    steps_per_epoch, rows_per_epoch = len(first_epoch), sum(len(rows) for rows in first_epoch)
    if s.schedule == "cosine":
        trainer.settings = replace(loop, schedule="cosine", total_steps=s.epochs * steps_per_epoch,
                                   warmup_steps=round(s.warmup_epochs * steps_per_epoch))
    return trainer, rows_per_epoch


def training_frame(files: Sequence[Path]) -> dict[str, object]:
    """The frame every training file's poses are in (the checkpoint records it, so that its estimates are
    never scored in another); ConfigError naming two files whose frames differ."""
    from unloc_stream.frames import frame_text, frames_metadata_of, pose_frame

    frames = [(f, pose_frame(frames_metadata_of(f))) for f in files]
    for f, frame in frames[1:]:
        if frame != frames[0][1]:
            raise ConfigError(f"{f}: its poses are in {frame_text(frame)}, those of {frames[0][0]} in "
                              f"{frame_text(frames[0][1])}: train on drives converted alike (convert them "
                              "again)")
    return frames[0][1] if frames else {}


def _save(s: TrainSettings, trainer: Trainer, sensors: SensorSet, meta: dict[str, object],
          place_map: PlaceMap | None) -> None:
    """The checkpoint and its train state, as one pair: Ctrl-C or SIGTERM waits until both are saved."""
    import os
    import signal

    import torch

    from unloc_core.checkpoint import save_checkpoint

    held = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    tmp = s.state_path.with_name(s.state_path.name + ".partial")
    try:
        save_checkpoint(s.output, trainer.model, trainer.normalizer, sensors, meta, place_map)
        torch.save(trainer.state_dict(), tmp)
        os.replace(tmp, s.state_path)
    except (OSError, RuntimeError) as exc:  # a full disk: one line, no .partial left
        tmp.unlink(missing_ok=True)
        raise OutputError(f"{s.output}: cannot write the checkpoint: {os_reason(exc)}") from None
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, held)


def train(settings: TrainSettings) -> Checkpoint | None:
    """Prepare the samples, train, write the checkpoint and its metrics after every epoch; returns the
    written checkpoint (None on the ranks other than 0 of a torchrun launch: rank 0 writes it)."""
    import os

    import torch

    from unloc_core.localizer import resolve_device
    from unloc_stream.batch.train_metrics import MetricsLog, epoch_scalars
    from unloc_stream.batch.train_scale import start_world
    from unloc_stream.progress import Progress
    from unloc_stream.rig import load_checkpoint, rig_of_files

    _check_paths(settings)
    s, base, cfg = _start(settings)
    sensor_set = _sensors(s, base)
    sensors = list(sensor_set)
    cache_dir = _cache_dir(s)
    device = resolve_device(s.device)
    world = start_world(device)
    if not world.main:
        s = replace(s, quiet=True)
    torch.set_num_threads(max(1, s.threads or (os.cpu_count() or 1) // world.local_size))
    frame = training_frame(s.files)  # before the slow part: a mix of frames is refused at once
    train_samples, val = _prepare_samples(s, cfg, sensors, cache_dir, world)
    trainer, rows_per_epoch = _build_trainer(s, cfg, base, sensor_set, train_samples, device)
    if s.resume:
        _load_state(s, trainer, device, base)
        if trainer.epoch >= s.epochs:
            print(f"{s.output}: already trained for {trainer.epoch} epochs (--epochs {s.epochs})")
            return load_checkpoint(s.output)

    world.wrap(trainer, s.batch_norm, s.compile)
    print(
        f"training {cfg.name} on {len(train_samples)} samples ({len(val)} validation), sensors "
        f"{', '.join(sensors)}, device {device}, {torch.get_num_threads()} threads{world.describe()}"
    )
    meta_base = {
        "frame": frame,
        "preset": cfg.name,
        "train_files": [str(f) for f in s.files],
        "val_files": [str(f) for f in s.val],
        "init": str(s.init) if s.init else "",
        "seed": s.seed,
        "run_options": s.run_options(),
        "rig": rig_of_files(s.files).only(sensors).to_dict(),
        "settings": s.record(),
        **s.extra_meta,
    }
    metrics = MetricsLog(s.output, trainer.epoch) if world.main else None
    while trainer.epoch < s.epochs:
        bar = Progress(f"epoch {trainer.epoch + 1}/{s.epochs}", total=rows_per_epoch, unit="samples",
                       enabled=not s.quiet)
        result = trainer.train_epoch(
            train_samples, on_batch=lambda n, loss, b=bar: b.update(n, extra=f"loss {loss:.4f}")
        )
        bar.close()
        if metrics is None:  # rank 0 validates, writes the metrics and the checkpoint
            continue
        line = f"epoch {result.epoch}/{s.epochs} loss {result.loss:.4f} {result.samples_per_s:.1f} samples/s"
        errors, val_loss = trainer.validate_with_loss(val) if val else ({}, None)
        if val:
            line += " | val " + val_text(errors)
        print(line, flush=True)
        lr = trainer.optimizer.param_groups[0]["lr"]
        weights = (trainer.loss_fn.s_t.item(), trainer.loss_fn.s_r.item())
        scalars = epoch_scalars(result.loss, val_loss, errors, lr, weights, result.samples_per_s)
        meta = {**meta_base, "epochs": trainer.epoch, "history": [h.to_dict() for h in trainer.history]}
        place_map = None
        if trainer.epoch == s.epochs and not s.no_map:
            place_map, meta["place_map_validation"] = build_place_map_with_errors(trainer, train_samples, val,
                                                                                  s.quiet)
        _save(s, trainer, sensor_set, meta, place_map)
        metrics.write(result.epoch, trainer.steps, scalars)  # the epochs the checkpoint holds
    world.finish()
    if metrics is None:
        return None
    metrics.close()
    print(f"wrote {s.output}")
    return load_checkpoint(s.output)
