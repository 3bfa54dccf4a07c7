"""The LiDAR stream: point MLP, scatter-max into cylinder voxels, CB + 4×CBD sparse blocks, max+avg pool."""

from __future__ import annotations

import torch
from torch import nn

from unloc_core.config import ModelConfig
from unloc_core.sparse import SparseConv3d, SparseTensor


class SparseActBN(nn.Module):
    """LeakyReLU, then BatchNorm over the active voxels' features (Cylinder3D's order)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.bn = nn.BatchNorm1d(channels)
        self.act = nn.LeakyReLU(0.1)

    def forward(self, x: SparseTensor) -> SparseTensor:
        """Activate and normalise the features of the same voxels."""
        return x.replace_features(self.bn(self.act(x.features)))


class AsymmetricPair(nn.Module):
    """Two submanifold convolutions with kernels k1 then k2, each followed by activation and BN."""

    def __init__(self, c_in: int, c_out: int, k1: tuple[int, int, int], k2: tuple[int, int, int],
                 backend: str) -> None:
        super().__init__()
        self.conv1 = SparseConv3d(c_in, c_out, k1, subm=True, backend=backend)
        self.norm1 = SparseActBN(c_out)
        self.conv2 = SparseConv3d(c_out, c_out, k2, subm=True, backend=backend)
        self.norm2 = SparseActBN(c_out)

    def forward(self, x: SparseTensor) -> SparseTensor:
        """conv k1 → act/BN → conv k2 → act/BN."""
        return self.norm2(self.conv2(self.norm1(self.conv1(x))))


class ConvBlock(nn.Module):
    """CB: stream (1,3,3)→(3,1,3) plus stream (3,1,3)→(1,3,3), added; CBD adds a strided 3×3×3 conv."""

    def __init__(self, c_in: int, c_out: int, stride: tuple[int, int, int] | None, backend: str) -> None:
        super().__init__()
        self.stream_a = AsymmetricPair(c_in, c_out, (1, 3, 3), (3, 1, 3), backend)
        self.stream_b = AsymmetricPair(c_in, c_out, (3, 1, 3), (1, 3, 3), backend)
        self.down = None
        if stride is not None:
            self.down = SparseConv3d(c_out, c_out, 3, stride=stride, padding=1, backend=backend)

    def forward(self, x: SparseTensor) -> SparseTensor:
        """Sum of both asymmetric streams, then the downsampling convolution when this is a CBD."""
        a = self.stream_a(x)
        b = self.stream_b(x)
        y = a.replace_features(a.features + b.features)
        return self.down(y) if self.down is not None else y


def scatter_max(values: torch.Tensor, index: torch.Tensor, size: int) -> torch.Tensor:
    """Row-wise max of `values` (P, C) grouped by `index` (P,) into (size, C)."""
    out = values.new_zeros((size, values.shape[1]))
    return out.scatter_reduce(0, index[:, None].expand_as(values), values, "amax", include_self=False)


def sparse_global_pool(x: SparseTensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample max and mean of the features over the active voxels: two (B, C) tensors."""
    b = x.indices[:, 0]
    mx = scatter_max(x.features, b, x.batch_size)
    total = x.features.new_zeros((x.batch_size, x.features.shape[1])).index_add(0, b, x.features)
    count = torch.bincount(b, minlength=x.batch_size).clamp(min=1).to(x.features.dtype)
    return mx, total / count[:, None]


class PointMLP(nn.Module):
    """Linear layers on the 9-value point features (BN, Linear, BN, ReLU, ...), as Cylinder3D's."""

    def __init__(self, in_dim: int, dims: tuple[int, ...]) -> None:
        super().__init__()
        layers: list[nn.Module] = [nn.BatchNorm1d(in_dim)]
        prev = in_dim
        for i, d in enumerate(dims):
            layers.append(nn.Linear(prev, d))
            if i < len(dims) - 1:
                layers += [nn.BatchNorm1d(d), nn.ReLU(inplace=True)]
            prev = d
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(P, 9) → (P, dims[-1])."""
        return self.net(x)


class Voxelize(nn.Module):
    """Unique voxel indices of the points and scatter-max of their MLP features → SparseTensor."""

    def __init__(self, grid_size: tuple[int, int, int]) -> None:
        super().__init__()
        self.grid_size = tuple(grid_size)

    def forward(self, point_feats: torch.Tensor, coords: torch.Tensor, batch_size: int) -> SparseTensor:
        """point_feats (P, C), coords (P, 4) sample/rho/theta/z → one feature row per occupied voxel."""
        X, Y, Z = self.grid_size
        keys = ((coords[:, 0] * X + coords[:, 1]) * Y + coords[:, 2]) * Z + coords[:, 3]
        uniq, inverse = torch.unique(keys, return_inverse=True)
        feats = scatter_max(point_feats, inverse, len(uniq))
        z = uniq % Z
        rest = uniq // Z
        y = rest % Y
        rest = rest // Y
        idx = torch.stack([rest // X, rest % X, y, z], dim=1)
        return SparseTensor(feats, idx, self.grid_size, batch_size, uniq)


class LidarStream(nn.Module):
    """Cylinder features → (B, D) LiDAR feature vector."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.point_mlp = PointMLP(9, cfg.point_mlp)
        self.voxelize = Voxelize(cfg.grid_size)
        backend = cfg.sparse_backend
        self.cb = ConvBlock(cfg.point_mlp[-1], cfg.cb_channels, None, backend)
        blocks = []
        prev = cfg.cb_channels
        for ch, stride in zip(cfg.cbd_channels, cfg.cbd_strides, strict=True):
            blocks.append(ConvBlock(prev, ch, tuple(stride), backend))
            prev = ch
        self.cbd = nn.ModuleList(blocks)
        pooled = 2 * prev
        self.project = nn.Identity() if pooled == cfg.feature_dim else nn.Linear(pooled, cfg.feature_dim)

    def encode(self, features: torch.Tensor, coords: torch.Tensor, batch_size: int) -> SparseTensor:
        """The sparse tensor after CB and every CBD (before pooling)."""
        x = self.voxelize(self.point_mlp(features), coords, batch_size)
        x = self.cb(x)
        for block in self.cbd:
            x = block(x)
        return x

    def forward(self, features: torch.Tensor, coords: torch.Tensor, batch_size: int) -> torch.Tensor:
        """3D max and average pooling of the encoded tensor, concatenated: (B, D)."""
        x = self.encode(features, coords, batch_size)
        mx, avg = sparse_global_pool(x)
        return self.project(torch.cat([mx, avg], dim=1))
