"""Mixed precision for training: the forward pass under autocast (bf16 or fp16), the loss in fp32, and for
fp16 a gradient scaler that keeps small gradients from flushing to zero and skips steps that overflow.

`StepLoss` is the network and the pose loss as one module, so that a data-parallel wrapper synchronises
the gradients of the learned loss weights along with the network's.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

PRECISIONS = ("fp32", "bf16", "fp16")
_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


class Precision:
    """How a step runs: `autocast()` around the forward pass, `backward`, `unscale` and `step`."""

    def __init__(self, name: str, device: torch.device) -> None:
        if name not in PRECISIONS:
            raise ValueError(f"unknown precision {name!r} (use {', '.join(PRECISIONS)})")
        self.name = name
        self.device_type = torch.device(device).type
        self.dtype = _DTYPES.get(name)
        self.scaler = torch.amp.GradScaler(self.device_type) if name == "fp16" else None

    def autocast(self) -> torch.autocast:
        """The autocast context of the forward pass (disabled for fp32)."""
        return torch.autocast(self.device_type, dtype=self.dtype or torch.float32,
                              enabled=self.dtype is not None)

    def backward(self, loss: torch.Tensor) -> None:
        """Backpropagate `loss` (scaled for fp16)."""
        (self.scaler.scale(loss) if self.scaler is not None else loss).backward()

    def unscale(self, optimizer: torch.optim.Optimizer) -> None:
        """Bring the gradients back to their true size before clipping or stepping."""
        if self.scaler is not None:
            self.scaler.unscale_(optimizer)

    def step(self, optimizer: torch.optim.Optimizer) -> None:
        """The optimiser step (skipped by the scaler when a gradient overflowed) and the scale's update."""
        if self.scaler is None:
            optimizer.step()
            return
        self.scaler.step(optimizer)
        self.scaler.update()

    def state_dict(self) -> dict[str, Any]:
        """The scaler's state (empty without one), kept with the optimiser's for a resumed run."""
        return self.scaler.state_dict() if self.scaler is not None else {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore `state_dict()`; a state from another precision is ignored."""
        if self.scaler is not None and state:
            self.scaler.load_state_dict(state)


class StepLoss(nn.Module):
    """One training pass: the network on the batches (under autocast), then the sum over sensors of
    weight × PoseLoss against the targets, in fp32. With no batch it returns a zero that still
    reaches the loss weights, so every process of a data-parallel step runs a backward pass."""

    def __init__(self, model: nn.Module, loss_fn: nn.Module, precision: Precision) -> None:
        super().__init__()
        self.model = model
        self.loss_fn = loss_fn
        self.precision = precision

    def forward(self, batches: dict[str, Any],
                targets: dict[str, tuple[torch.Tensor, torch.Tensor, float]]) -> torch.Tensor:
        """batches: {sensor: SensorBatch}; targets: {sensor: (t, log-q, weight)}."""
        if not batches:
            return sum((p.reshape(-1)[0] * 0.0 for p in self.loss_fn.parameters()),
                       start=torch.zeros((), device=next(self.loss_fn.parameters()).device))
        with self.precision.autocast():
            out = self.model(batches)
        loss = torch.zeros((), device=targets[next(iter(targets))][0].device)
        for sensor, (t, q, weight) in targets.items():
            t_pred, q_pred = out[sensor]
            loss = loss + weight * self.loss_fn(t_pred.float(), q_pred.float(), t, q)
        return loss
