"""`unloc train` at scale: the options (--precision, --accumulate, --batch-norm, --compile) and the
torchrun world a run is part of (rank 0 decodes into the cache first, prints, validates and writes;
every rank trains its share of each step, unloc_core.data_parallel)."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from unloc_stream import distributed
from unloc_stream.errors import UnlocError

if TYPE_CHECKING:
    import torch

    from unloc_core.trainer import Trainer


def add_scale_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of `unloc train` for GPUs and several processes."""
    parser.add_argument("--precision", choices=("fp32", "bf16", "fp16"), default="fp32",
                        help="autocast type of the forward pass (default fp32; bf16 on recent GPUs and CPUs; "
                             "fp16 with loss scaling)")
    parser.add_argument("--accumulate", type=int, default=1, metavar="K",
                        help="split each step's samples into K forward passes whose gradients add up: the "
                             "same step in about 1/K of the memory (--batch-size stays the samples per step)")
    parser.add_argument("--batch-norm", choices=("auto", "local", "sync", "frozen"), default="auto",
                        help="batch statistics under torchrun or --accumulate: sync (over the whole step; "
                             "GPUs), local (each process's own part), frozen (running statistics); auto: "
                             "sync on GPUs, local on the CPU")
    parser.add_argument("--compile", action="store_true",
                        help="torch.compile the image streams (dense convolutions; the LiDAR stream's sparse "
                             "shapes change every scan and stay eager)")


def scale_settings(args: argparse.Namespace) -> dict[str, Any]:
    """The TrainSettings fields these options set; UnlocError on a bad value."""
    if args.accumulate < 1:
        raise UnlocError(f"--accumulate {args.accumulate}: must be >= 1")
    if args.accumulate > args.batch_size:
        raise UnlocError(f"--accumulate {args.accumulate}: more passes than --batch-size {args.batch_size} "
                         "samples per step")
    return {"accumulate": args.accumulate, "precision": args.precision,
            "frozen_batchnorm": args.batch_norm == "frozen"}


@dataclass
class TrainWorld:
    """The launch this training process is part of (a world of one without torchrun)."""

    world: distributed.World
    backend: str
    local_size: int
    device: Any
    batchnorm: str = "local"

    @property
    def main(self) -> bool:
        """Rank 0."""
        return self.world.main

    @contextlib.contextmanager
    def cache_filled_by_rank0(self, cached: bool) -> Iterator[None]:
        """With a prepared-input cache, rank 0 decodes first and the other ranks then read its cache
        (not every rank decoding the same files); without one every rank decodes."""
        if self.world.distributed and cached and not self.main and not distributed.all_succeeded(True):
            raise UnlocError("rank 0 failed to prepare the inputs")
        ok = False
        try:
            yield
            ok = True
        finally:
            if self.world.distributed and cached and self.main:
                distributed.all_succeeded(ok)

    def wrap(self, trainer: Trainer, args: argparse.Namespace) -> None:
        """Make the trainer a rank of the launch (DDP), feed it from a thread ahead, and compile what
        --compile asks for."""
        from unloc_core.data_parallel import batchnorm_mode, make_data_parallel

        try:
            mode = batchnorm_mode(args.batch_norm, self.backend)
        except ValueError as exc:
            raise UnlocError(str(exc)) from None
        from unloc_stream.background import Prefetch

        # The next steps are collated (and on a GPU pinned and copied) while this one computes.
        trainer.ahead = lambda steps: Prefetch(steps, depth=2, name="train-inputs")
        if args.compile:
            for stream in (trainer.model.camera, trainer.model.radar):
                stream.compile()
        if self.world.distributed:
            make_data_parallel(trainer, self.world.rank, self.world.size, self.device, mode)
        self.batchnorm = mode

    def describe(self) -> str:
        """What the progress line adds about the launch."""
        if not self.world.distributed:
            return ""
        return (f", {self.world.size} processes ({self.backend}, batch norm {self.batchnorm}; each step's "
                f"samples shared between them)")

    def finish(self) -> None:
        """Leave the process group."""
        distributed.stop()


def start_world(args: argparse.Namespace, device: torch.device) -> TrainWorld:
    """Join the torchrun launch when there is one; other ranks than 0 print nothing."""
    world = distributed.world_from_env()
    backend = distributed.start(world, device.type)
    if world.distributed and device.type == "cuda":
        import torch

        device = torch.device("cuda", world.local_rank)
    if not world.main:
        args.quiet = True
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 (for the life of the process)
    try:
        local = int(os.environ.get("LOCAL_WORLD_SIZE", "1") or "1")
    except ValueError:
        local = 1
    return TrainWorld(world, backend, max(1, local), device)
