"""The shared regression module: two common FC layers, then a translation and a rotation head."""

from __future__ import annotations

import torch
from torch import nn


def _mlp(dims: list[int], final_relu: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if final_relu or i < len(dims) - 2:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class RegressionModule(nn.Module):
    """(B, D) feature → translation (B, 3) and log-quaternion (B, 3).

    Each head is FC layers of `head` sizes then a final FC to 3; the rotation head normalises its
    last hidden layer (LayerNorm), the paper's "normalised rotation branch" (a 3-vector log-quaternion
    itself must not be unit-normalised: its length is the rotation angle).
    """

    def __init__(self, dim: int, shared: tuple[int, ...], head: tuple[int, ...]) -> None:
        super().__init__()
        self.shared = _mlp([dim, *shared], final_relu=True)
        top = shared[-1] if shared else dim
        self.trans_head = nn.Sequential(_mlp([top, *head], final_relu=True), nn.Linear(head[-1], 3))
        self.rot_head = nn.Sequential(
            _mlp([top, *head], final_relu=True), nn.LayerNorm(head[-1]), nn.Linear(head[-1], 3)
        )
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, feature: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(t_norm, logq) for a batch of features."""
        h = self.shared(feature)
        return self.trans_head(h), self.rot_head(h)
