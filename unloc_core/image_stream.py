"""The camera/radar stream: ResNet prefix, fine-tuning convolutions, learnable positional encoding,
flatten, linear, slot attention, MLP + LayerNorm → one D-vector per image."""

from __future__ import annotations

import torch
from torch import nn

from unloc_core.config import ModelConfig
from unloc_core.resnet import ResNetPrefix
from unloc_core.slot_attention import SlotAttention


class FineTuning(nn.Module):
    """Groups of k×k conv-BN-ReLU, each group optionally closed by a 2×2 max-pool."""

    def __init__(self, c_in: int, groups: tuple[tuple[int, ...], ...], pools: tuple[bool, ...],
                 kernel: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        prev = c_in
        for group, pool in zip(groups, pools, strict=True):
            for ch in group:
                layers += [nn.Conv2d(prev, ch, kernel, padding=kernel // 2, bias=False),
                           nn.BatchNorm2d(ch), nn.ReLU(inplace=True)]
                prev = ch
            if pool:
                layers.append(nn.MaxPool2d(2))
        self.net = nn.Sequential(*layers)
        self.out_channels = prev

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, h, w) → (B, C', h', w')."""
        return self.net(x)


class PositionalEncoding(nn.Module):
    """A learnable (C, h, w) tensor added to the feature map."""

    def __init__(self, channels: int, side: int) -> None:
        super().__init__()
        self.pe = nn.Parameter(torch.randn(1, channels, side, side) * 0.02)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x + encoding; ValueError when the map size differs from the configured input size."""
        if x.shape[-2:] != self.pe.shape[-2:]:
            raise ValueError(
                f"feature map {tuple(x.shape[-2:])} does not match the positional encoding "
                f"{tuple(self.pe.shape[-2:])}: the image size differs from the model's config"
            )
        return x + self.pe


class SlotHead(nn.Module):
    """MLP and LayerNorm on every slot, then the mean over the K slots: (B, K, D) → (B, D)."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, dim))
        self.norm = nn.LayerNorm(dim)

    def forward(self, slots: torch.Tensor) -> torch.Tensor:
        """Refine each slot and pool them."""
        return self.norm(self.mlp(slots)).mean(dim=1)


class ImageStream(nn.Module):
    """(B, C, S, S) image → (B, D); radar streams get the extra 3×3 conv from 1 to 3 channels."""

    def __init__(self, cfg: ModelConfig, in_channels: int, size: int) -> None:
        super().__init__()
        self.size = size
        self.radar_conv = nn.Conv2d(1, 3, 3, padding=1) if in_channels == 1 else None
        self.resnet = ResNetPrefix(cfg.resnet_width, cfg.resnet_layers)
        self.finetune = FineTuning(self.resnet.out_channels, cfg.ft_channels, cfg.ft_pool, cfg.ft_kernel)
        side = cfg.feature_map_size(size)
        self.pos_enc = PositionalEncoding(self.finetune.out_channels, side)
        self.linear = nn.Linear(self.finetune.out_channels, cfg.feature_dim)
        self.slots = SlotAttention(cfg.feature_dim, cfg.num_slots, cfg.slot_iters, cfg.slot_mlp_hidden)
        self.head = SlotHead(cfg.feature_dim, cfg.slot_mlp_hidden)

    def tokens(self, image: torch.Tensor) -> torch.Tensor:
        """(B, N, D) tokens before slot attention."""
        x = self.radar_conv(image) if self.radar_conv is not None else image
        x = self.pos_enc(self.finetune(self.resnet(x)))
        return self.linear(x.flatten(2).transpose(1, 2))

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """The stream's feature vector (B, D)."""
        expected = 1 if self.radar_conv is not None else 3
        if image.ndim != 4 or image.shape[1] != expected:
            raise ValueError(f"image stream expects (B, {expected}, H, W), got {tuple(image.shape)}")
        return self.head(self.slots(self.tokens(image)))
