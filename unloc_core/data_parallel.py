"""Data-parallel training: a Trainer becomes one rank of several processes (a `torchrun` launch).

Every rank walks the same seeded order of steps (`Trainer.epoch_steps`, which depends on the seed and
the epoch only) and takes every world-th row of each step from its rank: a distributed sampler that keeps
the global batch, so `--batch-size` means samples per optimiser step whatever the number of processes,
and a run resumes with another world size. The network and the loss weights are wrapped in
DistributedDataParallel (nccl on GPUs, gloo on the CPU); each rank's loss is weighted by its share of
each sensor's rows, so the averaged gradient is the one-process gradient of the same step.

Batch normalisation: `sync` (SyncBatchNorm, statistics over the whole step; CUDA only), `local` (each
rank's own rows, what gloo on the CPU allows; the step then differs from one process by the batch
statistics only) or `frozen` (running statistics, so the step does not depend on the split at all).
"""

from __future__ import annotations

import torch
from torch import nn

from unloc_core.trainer import Trainer

BATCHNORM_MODES = ("auto", "local", "sync", "frozen")


def batchnorm_mode(requested: str, backend: str) -> str:
    """The batch-norm mode a launch uses: auto is sync on nccl and local otherwise; ValueError for sync
    where the backend cannot synchronise (SyncBatchNorm runs on CUDA tensors only)."""
    if requested not in BATCHNORM_MODES:
        raise ValueError(f"unknown batch-norm mode {requested!r} (use {', '.join(BATCHNORM_MODES)})")
    if requested == "auto":
        return "sync" if backend == "nccl" else "local"
    if requested == "sync" and backend not in ("nccl", ""):
        raise ValueError(f"--batch-norm sync needs GPUs (nccl); the {backend} backend cannot synchronise "
                         "batch statistics: use local or frozen")
    return requested


def make_data_parallel(trainer: Trainer, rank: int, world: int, device: torch.device, batchnorm: str) -> None:
    """Turn `trainer` into rank `rank` of `world` processes in the process group already joined.
    `batchnorm` is a mode of `batchnorm_mode` (frozen is the trainer's own setting)."""
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel

    if batchnorm == "sync":
        # Same Parameter objects, so the optimiser built over them stays valid.
        nn.SyncBatchNorm.convert_sync_batchnorm(trainer.model)
    trainer.rank, trainer.world = rank, world
    ids = [device.index if device.index is not None else torch.cuda.current_device()] \
        if device.type == "cuda" else None
    # A sensor absent from a rank's rows leaves its stream without gradients there (found each step).
    trainer.net = DistributedDataParallel(trainer.net, device_ids=ids, find_unused_parameters=True)

    def reduce_sum(value: float) -> float:
        t = torch.tensor([value], dtype=torch.float64, device=device if device.type == "cuda" else "cpu")
        dist.all_reduce(t)
        return float(t.item())

    trainer.reduce_sum = reduce_sum
