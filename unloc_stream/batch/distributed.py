"""The process group of a `torchrun` launch: which rank this process is, the backend (nccl on GPUs, gloo on
the CPU) and the few collective steps the commands need (a barrier, agreeing that every rank succeeded).

Without torchrun's environment (`WORLD_SIZE` unset or 1) every function treats the process as a world
of one and starts nothing, so the commands run unchanged.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import timedelta

from unloc_stream.errors import ConfigError, NetworkError

TIMEOUT_S = 1800.0
"""How long a collective waits for the other ranks (a rank still decoding its files is not an error)."""


@dataclass(frozen=True)
class World:
    """This process's place in the launch: rank, world size and the rank on its own machine."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        """Rank 0: the one that writes checkpoints, metrics and merged reports."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        """More than one process."""
        return self.size > 1


def world_from_env() -> World:
    """The world torchrun describes in RANK, WORLD_SIZE and LOCAL_RANK; a world of one without them."""
    values = {}
    for name, default in (("RANK", 0), ("WORLD_SIZE", 1), ("LOCAL_RANK", 0)):
        text = os.environ.get(name, "")
        try:
            values[name] = int(text) if text.strip() else default
        except ValueError:
            raise ConfigError(f"environment {name}={text!r}: not an integer (set by torchrun)") from None
    world = World(values["RANK"], values["WORLD_SIZE"], values["LOCAL_RANK"])
    if world.size < 1 or not 0 <= world.rank < world.size or world.local_rank < 0:
        raise ConfigError(f"environment RANK={world.rank} WORLD_SIZE={world.size} LOCAL_RANK="
                         f"{world.local_rank}: not a valid torchrun world")
    return world


def backend_for(device_type: str) -> str:
    """nccl for CUDA devices, gloo for the CPU."""
    return "nccl" if device_type == "cuda" else "gloo"


def start(world: World, device_type: str) -> str:
    """Join the process group (once) when the world has several processes; the backend, "" for one.
    On CUDA each process takes the GPU of its local rank."""
    if not world.distributed:
        return ""
    import torch
    import torch.distributed as dist

    backend = backend_for(device_type)
    if device_type == "cuda" and world.local_rank >= torch.cuda.device_count():
        raise ConfigError(f"LOCAL_RANK {world.local_rank}: this machine has {torch.cuda.device_count()} "
                         "GPU(s); start at most that many processes per node")
    use_local_gpu(world)
    if not dist.is_initialized():
        try:
            dist.init_process_group(backend, timeout=timedelta(seconds=TIMEOUT_S))
        except (RuntimeError, ValueError) as exc:
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise NetworkError(f"cannot join the torchrun process group ({backend}): {first}") from None
    return backend


def use_local_gpu(world: World) -> None:
    """In a world of several processes on a machine with GPUs, make `cuda` mean this local rank's GPU."""
    if not world.distributed:
        return
    import torch

    if torch.cuda.is_available():
        torch.cuda.set_device(world.local_rank % torch.cuda.device_count())


def all_succeeded(ok: bool) -> bool:
    """Whether every rank reached this point with ok=True (a barrier too); `ok` itself in a world of one."""
    import torch
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()):
        return ok
    device = "cuda" if dist.get_backend() == "nccl" else "cpu"
    flag = torch.tensor([1 if ok else 0], dtype=torch.int32, device=device)
    dist.all_reduce(flag, op=dist.ReduceOp.MIN)
    return bool(flag.item())


def stop() -> None:
    """Leave the process group if this process joined one."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
