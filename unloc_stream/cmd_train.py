"""Train UnLoc on the common-ground-truth samples (/unloc/samples) of converted MCAP files: every sensor of
a group adds its loss (the paper's six-sensor sum); Adam with the paper's lr 1e-4, weight decay 5e-4 and
batch 6 by default. Frames are decoded and preprocessed once, in worker processes, and cached on disk, so
later epochs and later runs never decode MCAP again. The checkpoint is written after every epoch, with
the epoch's losses and errors as CKPT.metrics.csv and TensorBoard events in CKPT.tensorboard/;
--resume continues it, --init fine-tunes another checkpoint on other data or fewer sensors."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from unloc_stream.cli import add_list_argument
from unloc_stream.errors import UnlocError, os_reason
from unloc_stream.train_scale import add_scale_arguments

if TYPE_CHECKING:
    from collections.abc import Iterator

    from unloc_core.config import ModelConfig
    from unloc_core.place_map import PlaceMap
    from unloc_core.preprocess import SensorBatch
    from unloc_core.trainer import Trainer, TrainSample

EXAMPLES = """examples:
  unloc train train1.mcap train2.mcap -o model.pt --preset small --epochs 20 --val val1.mcap,val2.mcap
  unloc train train.mcap -o model.pt --epochs 40 --resume
  unloc train apollo.mcap -o apollo.pt --init oxford.pt --sensors lidar --epochs 10
  unloc train train.mcap -o model.pt --epochs 12 --lr 3e-4 --weight-decay 0 --loss-init 0,0
  unloc train train.mcap -o model.pt --epochs 12 --lr 1e-3 --schedule cosine --warmup-epochs 1
  unloc train train.mcap -o model.pt --epochs 12 --lr 3e-4 --loss-init 0,0 --point-jitter 0.05
  unloc train train*.mcap -o model.pt --preset paper --device cuda --precision bf16 --accumulate 3
  torchrun --nproc-per-node 4 -m unloc_stream train train*.mcap -o model.pt --preset paper --device cuda
"""

STATE_SUFFIX = ".train-state.pt"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `unloc train`."""
    parser.add_argument(
        "files", nargs="+", type=Path, metavar="FILE.mcap", help="converted drives to train on"
    )
    parser.add_argument(
        "-o", "--output", type=Path, required=True, metavar="CKPT", help="checkpoint to write"
    )
    parser.add_argument(
        "--preset",
        choices=("small", "paper"),
        default=None,
        help="model size (default small; with --init/--resume the checkpoint's)",
    )
    parser.add_argument(
        "--config",
        type=Path,
        metavar="FILE.json",
        help="a JSON file holding an object of ModelConfig fields that override the preset (a custom size)",
    )
    parser.add_argument(
        "--sensors",
        metavar="L1,L2,C1,...",
        help="sensors to train (names or short names); default: every sensor in the files",
    )
    parser.add_argument("--epochs", type=int, default=40, help="total epochs (the paper's 40)")
    add_list_argument(parser, "--val", "FILE,...",
                      "validation drives (comma-separated); error per sensor is printed every epoch")
    parser.add_argument(
        "--holdout-every",
        type=int,
        default=10,
        metavar="K",
        help="without --val, hold out every K-th sample of the training files for validation (0: none)",
    )
    parser.add_argument(
        "--frames",
        choices=("all", "samples"),
        default="all",
        help="all: every labelled frame of each sensor with its own pose (about 5x the samples of a "
        "LiDAR, each step batch-size frames of every sensor); samples: the common-ground-truth groups only "
        "(the paper's)",
    )
    parser.add_argument(
        "--no-map",
        action="store_true",
        help="store no place map for the retrieval refinement (`--refine retrieval` of score and localize)",
    )
    parser.add_argument("--batch-size", type=int, default=6,
                        help="samples (with --frames all: frames of every sensor) per step (the paper's 6)")
    parser.add_argument("--lr", type=float, default=1e-4, help="Adam learning rate (the paper's 1e-4)")
    parser.add_argument(
        "--weight-decay", type=float, default=5e-4, help="Adam weight decay (the paper's 5e-4)"
    )
    parser.add_argument(
        "--loss-init",
        default="0,-3",
        metavar="S_T,S_R",
        help="start values of the learned loss weights (default 0,-3); 0,0 lets a short "
        "run learn translation (docs/model.md, 'Learning on the synthetic town')",
    )
    parser.add_argument(
        "--schedule",
        choices=("constant", "cosine"),
        default="constant",
        help="learning rate over the run: constant (the paper's) or cosine (warm-up, then a half "
        "cosine from --lr to 0 at the last epoch)",
    )
    parser.add_argument(
        "--warmup-epochs",
        type=float,
        default=1.0,
        metavar="E",
        help="with --schedule cosine, epochs of linear warm-up from 0 to --lr (default 1)",
    )
    parser.add_argument(
        "--augment",
        action="store_true",
        help="photometric jitter of the camera images while training (per-image gain and offset)",
    )
    parser.add_argument(
        "--point-jitter",
        type=float,
        default=0.0,
        metavar="M",
        help="Gaussian σ in metres added to every LiDAR point while training (0: off); 0.05 keeps the "
        "LiDAR stream from memorising its scans (docs/model.md)",
    )
    parser.add_argument(
        "--loss-weight-lr",
        type=float,
        default=None,
        metavar="LR",
        help="Adam learning rate of the learned loss weights s_t, s_r (default: --lr); a larger one "
        "lets them balance translation and rotation within a short run (docs/model.md)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the weights and of the sample order")
    parser.add_argument(
        "--resume", action="store_true", help="continue the run of -o CKPT (weights, optimiser, epoch)"
    )
    parser.add_argument(
        "--init", type=Path, metavar="CKPT", help="start from this checkpoint's weights (fine-tune)"
    )
    parser.add_argument("--device", default="auto", help="auto (cuda when present), cpu or cuda")
    parser.add_argument(
        "--threads", type=int, default=None, help="torch threads on the CPU (default: all cores)"
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="decoder processes for the first pass (default: all cores but one)",
    )
    parser.add_argument(
        "--cache-dir",
        type=Path,
        default=None,
        help="prepared-input cache (default $UNLOC_CACHE or ~/.cache/unloc)",
    )
    parser.add_argument(
        "--no-cache", action="store_true", help="do not read or write the prepared-input cache"
    )
    parser.add_argument("--force", action="store_true",
                        help="replace an existing -o CKPT (without it, an existing one is refused unless "
                             "--resume continues it)")
    add_scale_arguments(parser)
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress line")


RUN_OPTIONS = ("batch_size", "lr", "weight_decay", "seed", "loss_weight_lr", "loss_init", "schedule",
               "warmup_epochs", "augment", "point_jitter", "holdout_every", "frames")
"""The options that shape a run: stored in its checkpoint, so that --resume continues the same run."""


def run_options(args: argparse.Namespace) -> dict[str, object]:
    """This run's shaping options and its files (by name), for the checkpoint's meta."""
    return {**{key: getattr(args, key) for key in RUN_OPTIONS},
            "files": [f.name for f in args.files], "val": [f.name for f in args.val]}


def _adopt_run_options(args: argparse.Namespace, stored: dict[str, object] | None, ckpt: Path) -> None:
    """--resume continues the run as it was started: an option left at its default takes the run's
    value; one given with another value, or other files, is refused (one line naming each)."""
    if not stored:  # a checkpoint from before the options were stored: nothing to hold the run to
        return
    defaults = argparse.ArgumentParser()
    add_arguments(defaults)
    changed = []
    for key in RUN_OPTIONS:
        if key not in stored:
            continue
        given, was = getattr(args, key), stored[key]
        if given == defaults.get_default(key):
            setattr(args, key, was)
        elif given != was:
            changed.append(f"--{key.replace('_', '-')} {given} (the run's: {was})")
    for key, flag in (("files", "training files"), ("val", "--val files")):
        now = [f.name for f in getattr(args, key)]
        if key in stored and now != stored[key]:
            was = " ".join(stored[key]) or "(none)"  # type: ignore[arg-type]
            changed.append(f"{flag} {' '.join(now) or '(none)'} (the run's: {was})")
    if changed:
        raise UnlocError(f"--resume: {ckpt} continues the run it was started as; it differs in "
                         f"{'; '.join(changed)}; give the run's options, or train anew with --force")


def _loss_init(text: str) -> tuple[float, float]:
    """--loss-init S_T,S_R as two finite numbers."""
    import math

    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 2 or not all(math.isfinite(v) for v in values):
        raise UnlocError(f"--loss-init must be two numbers S_T,S_R, got {text!r}")
    return values[0], values[1]


def _fmt_val(val: dict[str, dict[str, float]]) -> str:
    from unloc_core.sensors import short_name

    return " | ".join(f"{short_name(s)} {v['t_mean_m']:.2f} m {v['r_mean_deg']:.2f}°" for s, v in val.items())


def _custom_config(path: Path, base: ModelConfig) -> ModelConfig:
    """The preset with the fields of a JSON file replaced; UnlocError naming the file on a bad field."""
    import json

    from unloc_core.config import ModelConfig

    try:
        changes = json.loads(path.read_text())
    except OSError as exc:
        raise UnlocError(f"{path}: cannot read: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise UnlocError(f"{path}: line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    if not isinstance(changes, dict):
        raise UnlocError(f"{path}: expected a JSON object of ModelConfig fields")
    data = base.to_dict()
    unknown = sorted(set(changes) - set(data))
    if unknown:
        raise UnlocError(f"{path}: unknown ModelConfig field(s) {', '.join(unknown)}")
    data.update(changes)
    data["name"] = str(changes.get("name", f"{base.name}-custom"))
    try:
        return ModelConfig.from_dict(data)
    except (TypeError, ValueError) as exc:
        raise UnlocError(f"{path}: {exc}") from None


def _place_map(trainer: Trainer, train: list[TrainSample], val: list[TrainSample], quiet: bool
               ) -> tuple[PlaceMap, dict[str, dict[str, float]]]:
    """The retrieval refinement's map of every training frame, and its errors on the validation samples
    (per sensor, as the trainer's validation gives them; the fusion of refined poses weighs by them)."""
    import time

    import numpy as np
    import torch

    from unloc_core.place_map import build_place_map
    from unloc_core.trainer import error_summary

    started = time.monotonic()
    pre, model = trainer.pre, trainer.model

    def chunks(samples: list[TrainSample], sensor: str
               ) -> Iterator[tuple[SensorBatch, list[TrainSample]]]:
        rows = [s for s in samples if sensor in s.inputs]
        for b0 in range(0, len(rows), 32):
            chunk = rows[b0 : b0 + 32]
            yield pre.collate(sensor, [s.inputs[sensor] for s in chunk]).to(trainer.device), chunk

    place_map = build_place_map(model, {
        sensor: ((batch, np.stack([s.position for s in chunk]), np.stack([s.orientation for s in chunk]))
                 for batch, chunk in chunks(train, sensor))
        for sensor in trainer.sensors})
    errors: dict[str, dict[str, float]] = {}
    with torch.no_grad():
        for sensor in place_map.sensors:
            located = [(place_map.locate_batch(model, batch), chunk) for batch, chunk in chunks(val, sensor)]
            if located:
                errors[sensor] = error_summary([s for _, chunk in located for s in chunk],
                                               np.concatenate([p for (p, _, _), _ in located]),
                                               np.concatenate([q for (_, q, _), _ in located]))
    frames = sum(len(p.descriptors) for p in place_map.sensors.values())
    took = time.monotonic() - started
    line = f"place map: {frames} frames of {len(place_map.sensors)} sensors in {took:.1f} s"
    if errors and not quiet:
        line += " | val " + _fmt_val(errors)
    print(line, flush=True)
    return place_map, errors


def run(args: argparse.Namespace) -> int:
    """Prepare the samples, train, write the checkpoint after every epoch."""
    import math
    import os
    import signal
    from dataclasses import replace

    import numpy as np
    import torch

    from unloc_core.checkpoint import load_checkpoint, save_checkpoint
    from unloc_core.config import preset
    from unloc_core.localizer import resolve_device
    from unloc_core.model import UnLoc
    from unloc_core.normalize import PoseNormalizer
    from unloc_core.preprocess import Preprocessor, preprocess_id
    from unloc_core.sensors import resolve_sensors
    from unloc_core.trainer import Trainer, TrainSample, TrainSettings
    from unloc_stream.cli import check_device
    from unloc_stream.mcap_writer import check_writable_dir, refuse_existing
    from unloc_stream.progress import Progress
    from unloc_stream.samples import (
        PrepareFactory,
        available_sensors,
        default_cache_dir,
        default_workers,
        load_prepared,
        read_samples,
    )
    from unloc_stream.scoring import sensor_order
    from unloc_stream.train_metrics import MetricsLog, epoch_scalars
    from unloc_stream.train_scale import scale_settings, start_world

    args.val = [Path(v) for v in args.val or []]
    if args.epochs < 1:
        raise UnlocError(f"--epochs {args.epochs}: must be >= 1")
    if args.batch_size < 2:  # batch norm needs two samples: every step of a batch of one is skipped
        raise UnlocError(f"--batch-size {args.batch_size}: must be >= 2 (the batch norms need two samples)")
    if not (math.isfinite(args.lr) and args.lr > 0):
        raise UnlocError(f"--lr {args.lr}: must be a finite number > 0")
    if not (math.isfinite(args.weight_decay) and args.weight_decay >= 0):
        raise UnlocError(f"--weight-decay {args.weight_decay}: must be a finite number >= 0")
    if args.holdout_every < 0 or args.holdout_every == 1:
        raise UnlocError(f"--holdout-every {args.holdout_every}: must be 0 (no holdout) or >= 2 (every "
                         "K-th sample; 1 would hold out every sample)")
    if args.threads is not None and args.threads < 1:
        raise UnlocError(f"--threads {args.threads}: must be >= 1")
    if args.workers is not None and args.workers < 0:
        raise UnlocError(f"--workers {args.workers}: must be >= 0 (0: decode in this process)")
    if args.sensors is not None and not args.sensors.strip(" ,"):
        raise UnlocError("--sensors: empty (give sensor names, e.g. L1,C1,R, or leave it out for all)")
    if not (args.warmup_epochs >= 0 and math.isfinite(args.warmup_epochs)):
        raise UnlocError(f"--warmup-epochs {args.warmup_epochs}: must be a number >= 0")
    _loss_init(args.loss_init)
    scale_settings(args)
    if args.loss_weight_lr is not None and not args.loss_weight_lr > 0:
        raise UnlocError(f"--loss-weight-lr must be positive, got {args.loss_weight_lr}")
    if not (args.point_jitter >= 0 and math.isfinite(args.point_jitter)):
        raise UnlocError(f"--point-jitter must be a distance >= 0 m, got {args.point_jitter}")
    if args.resume and args.init:
        raise UnlocError(
            "--resume continues -o CKPT; --init starts from another checkpoint: give one of them"
        )
    state_path = args.output.with_name(args.output.name + STATE_SUFFIX)
    for f in [*args.files, *args.val]:
        if not f.is_file():
            raise UnlocError(f"{f}: no such file")
    named = [f.resolve() for f in [*args.files, *args.val]]
    twice = next((f for i, f in enumerate(named) if f in named[:i]), None)
    if twice is not None:
        raise UnlocError(f"{twice}: given twice (its samples would count twice, or be both trained on and "
                         f"validated against)")
    if args.output.resolve() in named:
        raise UnlocError(f"{args.output}: the output would overwrite an input")
    check_writable_dir(args.output)
    refuse_existing(args.output, args.resume or args.force, ", or --resume to continue it")
    check_device(args.device)

    base = None
    if args.resume or args.init:
        src = args.output if args.resume else args.init
        if args.resume and not (src.is_file() and state_path.is_file()):
            raise UnlocError(f"{src}: nothing to resume (need {src} and {state_path.name})")
        try:
            base = load_checkpoint(src)
        except ValueError as exc:
            raise UnlocError(str(exc)) from None
        cfg = base.config
        if args.preset and not cfg.name.startswith(args.preset):
            raise UnlocError(f"--preset {args.preset} but {src} holds a {cfg.name} model")
        if args.resume:
            _adopt_run_options(args, base.meta.get("run_options"), src)
    else:
        cfg = preset(args.preset or "small")
    if args.config is not None:
        if base is not None:
            raise UnlocError(
                "--config sets the size of a new model; it cannot change that of --init/--resume"
            )
        cfg = _custom_config(args.config, cfg)

    try:
        if args.sensors:
            sensors = list(resolve_sensors(args.sensors))
        elif args.resume and base is not None:
            sensors = list(base.sensors)
        else:
            found: set[str] = set()
            for f in args.files:
                found.update(available_sensors(read_samples(f)))
            sensors = list(sensor_order(found))
    except ValueError as exc:
        raise UnlocError(f"--sensors: {exc}") from None

    if args.cache_dir is not None and not args.no_cache:
        try:
            args.cache_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UnlocError(f"--cache-dir {args.cache_dir}: cannot use it: {exc.strerror}") from None
        if not os.access(args.cache_dir, os.W_OK | os.X_OK):
            raise UnlocError(f"--cache-dir {args.cache_dir}: cannot use it: not writable")
    device = resolve_device(args.device)
    world = start_world(args, device)
    torch.set_num_threads(max(1, args.threads or (os.cpu_count() or 1) // world.local_size))
    workers = default_workers() if args.workers is None else max(0, args.workers)
    cache_dir = None if args.no_cache else (args.cache_dir or default_cache_dir())
    factory = PrepareFactory(cfg.to_dict())
    prep_id = preprocess_id(cfg)

    def prepare(files: list[Path], label: str, kind: str) -> list[list[TrainSample]]:
        out = []
        for f in files:
            with Progress(
                f"{label} {f.name}: decode + preprocess", unit="frames", enabled=not args.quiet
            ) as bar:
                groups, inputs, hit = load_prepared(f, sensors, factory, prep_id, cache_dir, workers, bar,
                                                    kind=kind)
            if hit:
                print(f"{f.name}: {len(groups)} samples from the prepared-input cache")
            out.append(
                [TrainSample(x, g.position, g.orientation) for g, x in zip(groups, inputs, strict=True) if x]
            )
        return out

    with world.cache_filled_by_rank0(cache_dir is not None):
        train_sets = prepare(list(args.files), "train", "frames" if args.frames == "all" else "samples")
        val_sets = prepare(list(args.val), "val", "samples") if args.val and world.main else []
    val: list[TrainSample] = []
    if args.val:
        train = [s for part in train_sets for s in part]
        val = [s for part in val_sets for s in part]
    elif args.holdout_every > 1:
        train, val = [], []
        for part in train_sets:
            for i, s in enumerate(part):
                (val if i % args.holdout_every == args.holdout_every - 1 else train).append(s)
    else:
        train = [s for part in train_sets for s in part]
    if not train:
        raise UnlocError("no training samples with any of the sensors " + ", ".join(sensors))

    if args.resume and base is not None:
        normalizer = base.normalizer
    else:
        normalizer = PoseNormalizer.fit(np.stack([s.position for s in train]))
    torch.manual_seed(args.seed)
    model = base.build_model() if base is not None else UnLoc(cfg)
    settings = TrainSettings(
        args.batch_size,
        args.lr,
        args.weight_decay,
        args.seed,
        loss_weight_lr=args.loss_weight_lr,
        loss_init=_loss_init(args.loss_init),
        augment=args.augment,
        point_jitter_m=args.point_jitter,
        **scale_settings(args),
    )
    trainer = Trainer(model, Preprocessor(cfg), normalizer, sensors, settings, device)
    first_epoch = trainer.epoch_steps(train, 0)
    steps_per_epoch, rows_per_epoch = len(first_epoch), sum(len(rows) for rows in first_epoch)
    if args.schedule == "cosine":
        trainer.settings = replace(settings, schedule="cosine", total_steps=args.epochs * steps_per_epoch,
                                   warmup_steps=round(args.warmup_epochs * steps_per_epoch))
    if args.resume:
        import pickle
        import warnings

        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # torch's note on the pickle protocol of the file
                state = torch.load(state_path, map_location=device, weights_only=True)
        except pickle.UnpicklingError:
            raise UnlocError(f"{state_path}: cannot resume from it: it holds objects other than tensors and "
                             "plain values, which could run code when loaded; refused") from None
        except Exception as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            raise UnlocError(f"{state_path}: cannot resume from it ({type(exc).__name__}: {first})") from None
        try:
            trainer.load_state_dict(state)
        except Exception as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            raise UnlocError(f"{state_path}: cannot resume from it ({type(exc).__name__}: {first})") from None
        saved = base.meta.get("epochs") if base is not None else None
        if saved is not None and int(saved) != trainer.epoch:  # killed between the two saves
            raise UnlocError(f"{args.output}: holds epoch {saved} but {state_path.name} epoch "
                             f"{trainer.epoch} (a save was cut short); resume is not possible, train anew "
                             "with --force")
        if trainer.epoch >= args.epochs:
            print(f"{args.output}: already trained for {trainer.epoch} epochs (--epochs {args.epochs})")
            return 0

    world.wrap(trainer, args)
    print(
        f"training {cfg.name} on {len(train)} samples ({len(val)} validation), sensors "
        f"{', '.join(sensors)}, device {device}, {torch.get_num_threads()} threads{world.describe()}"
    )
    meta_base = {
        "preset": cfg.name,
        "train_files": [str(f) for f in args.files],
        "val_files": [str(f) for f in args.val],
        "init": str(args.init) if args.init else "",
        "seed": args.seed,
        "run_options": run_options(args),
    }
    metrics = MetricsLog(args.output, trainer.epoch) if world.main else None
    while trainer.epoch < args.epochs:
        bar = Progress(
            f"epoch {trainer.epoch + 1}/{args.epochs}",
            total=rows_per_epoch,
            unit="samples",
            enabled=not args.quiet,
        )
        result = trainer.train_epoch(
            train, on_batch=lambda n, loss, b=bar: b.update(n, extra=f"loss {loss:.4f}")
        )
        bar.close()
        if not world.main:  # rank 0 validates, writes the metrics and the checkpoint
            continue
        line = (
            f"epoch {result.epoch}/{args.epochs} loss {result.loss:.4f} {result.samples_per_s:.1f} samples/s"
        )
        errors, val_loss = trainer.validate_with_loss(val) if val else ({}, None)
        if val:
            line += " | val " + _fmt_val(errors)
        print(line, flush=True)
        lr = trainer.optimizer.param_groups[0]["lr"]
        weights = (trainer.loss_fn.s_t.item(), trainer.loss_fn.s_r.item())
        scalars = epoch_scalars(result.loss, val_loss, errors, lr, weights, result.samples_per_s)
        meta = {**meta_base, "epochs": trainer.epoch, "history": [h.to_dict() for h in trainer.history]}
        place_map = None
        if trainer.epoch == args.epochs and not args.no_map:
            place_map, meta["place_map_validation"] = _place_map(trainer, train, val, args.quiet)
        # The checkpoint and its train state are one pair: Ctrl-C or SIGTERM waits until both are saved.
        held = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        try:
            save_checkpoint(args.output, trainer.model, normalizer, sensors, meta, place_map)
            tmp = state_path.with_name(state_path.name + ".partial")
            torch.save(trainer.state_dict(), tmp)
            os.replace(tmp, state_path)
        except (OSError, RuntimeError) as exc:  # a full disk: one line, no .partial left
            state_path.with_name(state_path.name + ".partial").unlink(missing_ok=True)
            raise UnlocError(f"{args.output}: cannot write the checkpoint: {os_reason(exc)}") from None
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, held)
        metrics.write(result.epoch, trainer.steps, scalars)  # the epochs the checkpoint holds
    world.finish()
    if metrics is not None:
        metrics.close()
        print(f"wrote {args.output}")
    return 0
