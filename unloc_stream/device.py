"""The torch device a command runs the network on: checked before any work is done."""

from __future__ import annotations

from unloc_stream.errors import ConfigError

DEVICE_HELP = "auto (cuda when present), cpu or cuda"
"""The help of --device, the same for every command that runs the network (localize, train, score)."""


def check_device(name: str) -> None:
    """ConfigError for a --device this torch cannot use."""
    import torch

    if name == "auto":
        return
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        raise ConfigError(f"--device {name}: not a torch device (auto, cpu, cuda or cuda:N)") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"--device {name}: CUDA is not available here (no GPU, or a CPU-only torch); "
                              f"use cpu")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ConfigError(f"--device {name}: there are {torch.cuda.device_count()} CUDA device(s)")
    elif device.type != "cpu":
        raise ConfigError(f"--device {name}: only cpu and cuda are supported")
