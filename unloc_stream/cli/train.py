"""Train UnLoc on the common-ground-truth samples (/unloc/samples) of converted MCAP files: every sensor of
a group adds its loss (the paper's six-sensor sum); Adam with the paper's lr 1e-4, weight decay 5e-4 and
batch 6 by default. Frames are decoded and preprocessed once, in worker processes, and cached on disk, so
later epochs and later runs never decode MCAP again. The checkpoint is written after every epoch, with
the epoch's losses and errors as CKPT.metrics.csv and TensorBoard events in CKPT.tensorboard/;
--resume continues it, --init fine-tunes another checkpoint on other data or fewer sensors."""

from __future__ import annotations

import argparse
from pathlib import Path

from unloc_stream.batch.training import DEFAULTS
from unloc_stream.cli.arguments import add_device_argument, add_list_argument, settings_from_args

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
    parser.add_argument("--epochs", type=int, default=DEFAULTS["epochs"],
                        help="total epochs (the paper's 40)")
    add_list_argument(parser, "--val", "FILE,...",
                      "validation drives (comma-separated); error per sensor is printed every epoch")
    parser.add_argument(
        "--holdout-every",
        type=int,
        default=DEFAULTS["holdout_every"],
        metavar="K",
        help="without --val, hold out every K-th sample of the training files for validation (0: none)",
    )
    parser.add_argument(
        "--frames",
        choices=("all", "samples"),
        default=DEFAULTS["frames"],
        help="all: every labelled frame of each sensor with its own pose (about 5x the samples of a "
        "LiDAR, each step batch-size frames of every sensor); samples: the common-ground-truth groups only "
        "(the paper's)",
    )
    parser.add_argument(
        "--no-map",
        action="store_true",
        help="store no place map for the retrieval refinement (`--refine retrieval` of score and localize)",
    )
    _add_optimiser_arguments(parser)
    _add_run_arguments(parser)


def _add_optimiser_arguments(parser: argparse.ArgumentParser) -> None:
    """The optimiser, the loss weights, the schedule and the augmentation."""
    parser.add_argument("--batch-size", type=int, default=DEFAULTS["batch_size"],
                        help="samples (with --frames all: frames of every sensor) per step (the paper's 6)")
    parser.add_argument("--lr", type=float, default=DEFAULTS["lr"],
                        help="Adam learning rate (the paper's 1e-4)")
    parser.add_argument(
        "--weight-decay", type=float, default=DEFAULTS["weight_decay"],
        help="Adam weight decay (the paper's 5e-4)"
    )
    parser.add_argument(
        "--loss-init",
        default=DEFAULTS["loss_init"],
        metavar="S_T,S_R",
        help="start values of the learned loss weights (default 0,-3); 0,0 lets a short "
        "run learn translation (docs/model.md, 'Learning on the synthetic town')",
    )
    parser.add_argument(
        "--schedule",
        choices=("constant", "cosine"),
        default=DEFAULTS["schedule"],
        help="learning rate over the run: constant (the paper's) or cosine (warm-up, then a half "
        "cosine from --lr to 0 at the last epoch)",
    )
    parser.add_argument(
        "--warmup-epochs",
        type=float,
        default=DEFAULTS["warmup_epochs"],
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
        default=DEFAULTS["point_jitter"],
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
    parser.add_argument("--seed", type=int, default=DEFAULTS["seed"],
                        help="seed of the weights and of the sample order")

def _add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """Resume or fine-tune, the device and threads, the prepared-input cache."""
    parser.add_argument(
        "--resume", action="store_true", help="continue the run of -o CKPT (weights, optimiser, epoch)"
    )
    parser.add_argument(
        "--init", type=Path, metavar="CKPT", help="start from this checkpoint's weights (fine-tune)"
    )
    add_device_argument(parser)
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
    _add_scale_arguments(parser)
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress line")


def _add_scale_arguments(parser: argparse.ArgumentParser) -> None:
    """The options for GPUs and several processes (torchrun)."""
    parser.add_argument("--precision", choices=("fp32", "bf16", "fp16"), default=DEFAULTS["precision"],
                        help="autocast type of the forward pass (default fp32; bf16 on recent GPUs and CPUs; "
                             "fp16 with loss scaling)")
    parser.add_argument("--accumulate", type=int, default=DEFAULTS["accumulate"], metavar="K",
                        help="split each step's samples into K forward passes whose gradients add up: the "
                             "same step in about 1/K of the memory (--batch-size stays the samples per step)")
    parser.add_argument("--batch-norm", choices=("auto", "local", "sync", "frozen"),
                        default=DEFAULTS["batch_norm"],
                        help="batch statistics under torchrun or --accumulate: sync (over the whole step; "
                             "GPUs), local (each process's own part), frozen (running statistics); auto: "
                             "sync on GPUs, local on the CPU")
    parser.add_argument("--compile", action="store_true",
                        help="torch.compile the image streams (dense convolutions; the LiDAR stream's sparse "
                             "shapes change every scan and stay eager)")


def run(args: argparse.Namespace) -> int:
    """Train with the settings the arguments give (unloc_stream.batch.training.train)."""
    from unloc_stream.batch.training import TrainSettings, train

    train(settings_from_args(TrainSettings, args))
    return 0
