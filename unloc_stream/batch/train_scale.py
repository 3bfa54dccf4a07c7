"""Training at scale: the torchrun world a run is part of (rank 0 decodes into the cache first, prints,
validates and writes; every rank trains its share of each step, unloc_core.data_parallel), the batch-norm
mode, the inputs collated ahead and the compiled image streams."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from unloc_stream.batch import distributed
from unloc_stream.errors import ConfigError, InputError

if TYPE_CHECKING:
    import torch

    from unloc_core.trainer import Trainer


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
            raise InputError("rank 0 failed to prepare the inputs")
        ok = False
        try:
            yield
            ok = True
        finally:
            if self.world.distributed and cached and self.main:
                distributed.all_succeeded(ok)

    def wrap(self, trainer: Trainer, batch_norm: str, compile_streams: bool) -> None:
        """Make the trainer a rank of the launch (DDP) with the batch-norm mode asked for (auto, local,
        sync, frozen), feed it from a thread ahead, and compile the image streams if asked."""
        from unloc_core.data_parallel import batchnorm_mode, make_data_parallel

        try:
            mode = batchnorm_mode(batch_norm, self.backend)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        from unloc_stream.batch.background import Prefetch

        # The next steps are collated (and on a GPU pinned and copied) while this one computes.
        trainer.ahead = lambda steps: Prefetch(steps, depth=2, name="train-inputs")
        if compile_streams:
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


def start_world(device: torch.device) -> TrainWorld:
    """Join the torchrun launch when there is one; other ranks than 0 print nothing (the caller also
    turns their progress lines off)."""
    world = distributed.world_from_env()
    backend = distributed.start(world, device.type)
    if world.distributed and device.type == "cuda":
        import torch

        device = torch.device("cuda", world.local_rank)
    if not world.main:
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 (for the life of the process)
    try:
        local = int(os.environ.get("LOCAL_WORLD_SIZE", "1") or "1")
    except ValueError:
        local = 1
    return TrainWorld(world, backend, max(1, local), device)
