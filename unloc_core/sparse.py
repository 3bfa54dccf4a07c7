"""Sparse 3D convolution in pure PyTorch: a rulebook from sorted voxel keys and `searchsorted`,
then gather–matmul, with the scatter done as a gather through the transposed rulebook (so the
backward pass needs no scatter-add either); submanifold and strided, behind a backend interface.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import torch
from torch import nn


def voxel_keys(indices: torch.Tensor, spatial_shape: tuple[int, int, int]) -> torch.Tensor:
    """Linear int64 key of (b, x, y, z) voxel indices; sorting keys sorts by sample, then x, y, z."""
    X, Y, Z = spatial_shape
    return ((indices[:, 0] * X + indices[:, 1]) * Y + indices[:, 2]) * Z + indices[:, 3]


def keys_to_indices(keys: torch.Tensor, spatial_shape: tuple[int, int, int]) -> torch.Tensor:
    """Inverse of voxel_keys: (N,) keys → (N, 4) indices."""
    X, Y, Z = spatial_shape
    z = keys % Z
    rest = keys // Z
    y = rest % Y
    rest = rest // Y
    x = rest % X
    b = rest // X
    return torch.stack([b, x, y, z], dim=1)


@dataclass
class Rulebook:
    """Kernel-offset maps between input and output voxels.

    fwd[q, k] is the input row feeding output q through offset k (or N_in where none does);
    bwd[p, k] is the output row that input p feeds through offset k (or N_out). The backward pass
    gathers through `bwd`, so neither direction needs a scatter. A submanifold rulebook makes `bwd`
    only when a gradient first needs it: inference never does.
    """

    fwd: torch.Tensor
    out_indices: torch.Tensor
    out_keys: torch.Tensor
    out_shape: tuple[int, int, int]
    n_in: int
    _bwd: torch.Tensor | None = None

    @property
    def bwd(self) -> torch.Tensor:
        """The transposed map (made on first use)."""
        if self._bwd is None:
            self._bwd = _transpose_map(self.fwd, self.n_in)
        return self._bwd


@dataclass
class SparseTensor:
    """Active voxels: features (N, C) and indices (N, 4) = (sample, x, y, z), sorted by key."""

    features: torch.Tensor
    indices: torch.Tensor
    spatial_shape: tuple[int, int, int]
    batch_size: int
    keys: torch.Tensor = field(default=None)  # type: ignore[assignment]
    cache: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.keys is None:
            self.keys = voxel_keys(self.indices, self.spatial_shape)

    @classmethod
    def from_unsorted(
        cls, features: torch.Tensor, indices: torch.Tensor, spatial_shape: tuple[int, int, int],
        batch_size: int,
    ) -> SparseTensor:
        """Build from unique voxels in any order (sorts them by key)."""
        keys = voxel_keys(indices, spatial_shape)
        order = torch.argsort(keys)
        return cls(features[order], indices[order], tuple(spatial_shape), batch_size, keys[order])

    @classmethod
    def from_dense(cls, dense: torch.Tensor) -> SparseTensor:
        """(B, C, X, Y, Z) dense tensor → SparseTensor of its sites where any channel is non-zero."""
        mask = dense.abs().sum(dim=1) != 0
        idx = mask.nonzero()
        feats = dense.permute(0, 2, 3, 4, 1)[mask]
        shape = (int(dense.shape[2]), int(dense.shape[3]), int(dense.shape[4]))
        return cls(feats, idx, shape, int(dense.shape[0]))

    def replace_features(self, features: torch.Tensor) -> SparseTensor:
        """Same voxels (and rulebook cache), new features."""
        return SparseTensor(features, self.indices, self.spatial_shape, self.batch_size, self.keys,
                            self.cache)

    def dense(self) -> torch.Tensor:
        """(B, C, X, Y, Z) dense tensor with zeros at inactive sites."""
        C = self.features.shape[1]
        out = self.features.new_zeros((self.batch_size, *self.spatial_shape, C))
        i = self.indices
        out[i[:, 0], i[:, 1], i[:, 2], i[:, 3]] = self.features
        return out.permute(0, 4, 1, 2, 3).contiguous()


def _lookup(sorted_keys: torch.Tensor, query: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Positions of query keys in sorted_keys and whether each was found."""
    pos = torch.searchsorted(sorted_keys, query)
    pos_c = pos.clamp(max=max(len(sorted_keys) - 1, 0))
    found = (pos < len(sorted_keys)) & (sorted_keys[pos_c] == query)
    return pos_c, found


def _transpose_map(fwd: torch.Tensor, n_in: int) -> torch.Tensor:
    """bwd[p, k] = q where fwd[q, k] = p (each input meets an offset at most once); n_out where none."""
    n_out, K = fwd.shape
    bwd = torch.full((n_in + 1, K), n_out, dtype=torch.int64, device=fwd.device)
    cols = torch.arange(K, device=fwd.device).expand(n_out, K)
    rows = torch.arange(n_out, device=fwd.device)[:, None].expand(n_out, K)
    bwd[fwd.reshape(-1), cols.reshape(-1)] = rows.reshape(-1)
    return bwd[:n_in].contiguous()


def _outer_keys(
    batch: torch.Tensor, per_axis: list[tuple[torch.Tensor, torch.Tensor]], shape: tuple[int, int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, K) voxel keys and validity from per-axis (N, k) target coordinates and their validity,
    combined by broadcasting in kernel-offset order (kx slowest, as conv3d's weight)."""
    keys, ok = batch, None
    for (c, valid), size in zip(per_axis, shape, strict=True):
        keys = (keys[:, :, None] * size + c[:, None, :]).reshape(len(c), -1)
        ok = valid if ok is None else (ok[:, :, None] & valid[:, None, :]).reshape(len(c), -1)
    return keys, ok


def build_rulebook(
    x: SparseTensor,
    kernel: tuple[int, int, int],
    stride: tuple[int, int, int],
    padding: tuple[int, int, int],
    subm: bool,
) -> Rulebook:
    """Connect input and output voxels for every kernel offset (cross-correlation, as conv3d)."""
    dev = x.indices.device
    n_in = len(x.keys)
    coords = x.indices[:, 1:]
    batch = x.indices[:, :1]
    if subm:
        # Output sites = input sites; the input of offset o for output p sits at p + o - pad.
        per_axis = []
        for axis, (k, p, size) in enumerate(zip(kernel, padding, x.spatial_shape, strict=True)):
            c = coords[:, axis:axis + 1] + torch.arange(-p, k - p, device=dev)  # (N, k)
            per_axis.append((c, (c >= 0) & (c < size)))
        nb_keys, inside = _outer_keys(batch, per_axis, x.spatial_shape)
        pos, found = _lookup(x.keys, nb_keys.reshape(-1))
        found = found.reshape(n_in, -1) & inside
        fwd = torch.where(found, pos.reshape(n_in, -1), n_in)
        return Rulebook(fwd, x.indices, x.keys, x.spatial_shape, n_in)
    out_shape = tuple(
        (s + 2 * p - k) // t + 1 for s, p, k, t in zip(x.spatial_shape, padding, kernel, stride, strict=True)
    )
    # The output q that input p feeds through offset o: q = (p + pad - o) / stride when exact.
    per_axis = []
    for axis, (k, p, t, size) in enumerate(zip(kernel, padding, stride, out_shape, strict=True)):
        num = coords[:, axis:axis + 1] + p - torch.arange(k, device=dev)  # (N, k)
        if t & (t - 1) == 0:  # a power of two (the usual 1 and 2): a shift, floor division below zero too
            q, exact = num >> (t.bit_length() - 1), (num & (t - 1)) == 0
        else:
            q = torch.div(num, t, rounding_mode="floor")
            exact = num - q * t == 0
        per_axis.append((q, exact & (q >= 0) & (q < size)))
    q_keys, ok = _outer_keys(batch, per_axis, out_shape)
    out_keys, inverse = torch.unique(q_keys[ok], return_inverse=True)  # sorted; each reach's output row
    n_out = len(out_keys)
    bwd = torch.full_like(q_keys, n_out)
    bwd[ok] = inverse
    fwd = _transpose_map(bwd, n_out) if n_out else torch.zeros((0, math.prod(kernel)), dtype=torch.int64,
                                                               device=dev)
    return Rulebook(fwd, keys_to_indices(out_keys, out_shape), out_keys, out_shape, n_in, bwd)


def _chunk_rows(n: int, width: int, budget: int = 1 << 22) -> int:
    """Rows per chunk so that a gathered (rows, width) block stays near `budget` elements."""
    return max(1, min(n, budget // max(width, 1)))


def _gather_matmul(src: torch.Tensor, index: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """out[r] = sum_k src_padded[index[r, k]] @ w[k], in row chunks; src_padded has a zero last row."""
    K, c_in, c_out = w.shape
    padded = torch.cat([src, src.new_zeros((1, c_in))])
    wm = w.reshape(K * c_in, c_out)
    n = len(index)
    step = _chunk_rows(n, K * c_in)
    if step >= n:
        return padded.index_select(0, index.reshape(-1)).reshape(n, K * c_in) @ wm
    out = src.new_empty((n, c_out))
    for i in range(0, n, step):
        idx = index[i:i + step]
        out[i:i + step] = padded.index_select(0, idx.reshape(-1)).reshape(len(idx), K * c_in) @ wm
    return out


def _compute_dtype(feats: torch.Tensor) -> torch.dtype:
    """The type the convolution's matmuls run in: autocast's where it is on, else the features'."""
    device = feats.device.type
    if torch.is_autocast_enabled(device):
        return torch.get_autocast_dtype(device)
    return feats.dtype


class _RulebookConv(torch.autograd.Function):
    """y = conv(x) through a rulebook; forward and both gradients are gather + matmul. Under autocast
    the matmuls run in its type (the weight gradient is summed in fp32) and the gradients come back
    in the types of the inputs."""

    @staticmethod
    def forward(ctx, feats: torch.Tensor, w: torch.Tensor, rb: Rulebook) -> torch.Tensor:  # type: ignore[override]
        dtype = _compute_dtype(feats)
        ctx.types = (feats.dtype, w.dtype)
        feats, w = feats.to(dtype), w.to(dtype)
        ctx.save_for_backward(feats, w)
        ctx.rulebook = rb
        return _gather_matmul(feats, rb.fwd, w)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):  # type: ignore[override]
        feats, w = ctx.saved_tensors
        fwd = ctx.rulebook.fwd
        grad_out = grad_out.to(feats.dtype).contiguous()
        grad_x = grad_w = None
        if ctx.needs_input_grad[0]:
            grad_x = _gather_matmul(grad_out, ctx.rulebook.bwd, w.transpose(1, 2).contiguous())
            grad_x = grad_x.to(ctx.types[0])
        if ctx.needs_input_grad[1]:
            K, c_in, c_out = w.shape
            padded = torch.cat([feats, feats.new_zeros((1, c_in))])
            n = len(fwd)
            step = _chunk_rows(n, K * c_in)
            acc = feats.new_zeros((K * c_in, c_out), dtype=torch.promote_types(feats.dtype, torch.float32))
            for i in range(0, n, step):
                idx = fwd[i:i + step]
                cols = padded.index_select(0, idx.reshape(-1)).reshape(len(idx), K * c_in)
                acc += (cols.T @ grad_out[i:i + step]).to(acc.dtype)
            grad_w = acc.reshape(K, c_in, c_out).to(ctx.types[1])
        return grad_x, grad_w, None


class SparseConvBackend(Protocol):
    """What a sparse-convolution backend provides: y = conv(x) at the rulebook's output voxels."""

    name: str

    def conv(
        self,
        x: SparseTensor,
        weight: torch.Tensor,
        bias: torch.Tensor | None,
        stride: tuple[int, int, int],
        padding: tuple[int, int, int],
        subm: bool,
    ) -> SparseTensor:
        """The convolution of `x` (its features at its voxels) at the rulebook's output voxels."""
        ...


class TorchRulebookBackend:
    """The default backend: exact, deterministic, any device; rulebooks cached on the input tensor."""

    name = "torch"

    def conv(
        self,
        x: SparseTensor,
        weight: torch.Tensor,
        bias: torch.Tensor | None,
        stride: tuple[int, int, int],
        padding: tuple[int, int, int],
        subm: bool,
    ) -> SparseTensor:
        """weight is (C_out, C_in, kx, ky, kz) as torch.nn.functional.conv3d's."""
        rb = cached_rulebook(x, weight, stride, padding, subm)
        out = _RulebookConv.apply(x.features, offset_weights(weight), rb)
        return conv_output(x, rb, out, bias, subm)


def cached_rulebook(x: SparseTensor, weight: torch.Tensor, stride: tuple[int, int, int],
                    padding: tuple[int, int, int], subm: bool) -> Rulebook:
    """The rulebook of a convolution with this weight's kernel over `x`, built once and kept on `x`
    (every backend shares it)."""
    kernel = (int(weight.shape[2]), int(weight.shape[3]), int(weight.shape[4]))
    key = (kernel, stride, padding, subm)
    rb = x.cache.get(key)
    if rb is None:
        with torch.no_grad():
            rb = build_rulebook(x, kernel, stride, padding, subm)
        x.cache[key] = rb
    return rb


def offset_weights(weight: torch.Tensor) -> torch.Tensor:
    """conv3d's (C_out, C_in, kx, ky, kz) weight as (K, C_in, C_out), one matrix per kernel offset."""
    return weight.permute(2, 3, 4, 1, 0).reshape(-1, int(weight.shape[1]), int(weight.shape[0]))


def conv_output(x: SparseTensor, rb: Rulebook, out: torch.Tensor, bias: torch.Tensor | None,
                subm: bool) -> SparseTensor:
    """The convolution's output features (plus bias) at the rulebook's output voxels."""
    if bias is not None:
        out = out + bias
    if subm:
        return x.replace_features(out)
    return SparseTensor(out, rb.out_indices, rb.out_shape, x.batch_size, rb.out_keys)


_BACKENDS: dict[str, SparseConvBackend] = {"torch": TorchRulebookBackend()}


def get_backend(name: str) -> SparseConvBackend:
    """The named backend; ValueError when it is unknown or its package is not installed."""
    if name not in _BACKENDS and name == "gather_scatter":
        import unloc_core.sparse_gather_scatter  # noqa: F401 (registers it)
    if name in _BACKENDS:
        return _BACKENDS[name]
    if name == "spconv":
        try:
            import spconv.pytorch  # noqa: F401
        except ImportError:
            raise ValueError("sparse backend 'spconv': spconv not installed") from None
        raise ValueError("sparse backend 'spconv': no adapter registered; call register_backend()")
    raise ValueError(f"unknown sparse backend {name!r} (known: {', '.join(_BACKENDS)})")


def register_backend(backend: SparseConvBackend) -> None:
    """Make another backend (e.g. an spconv adapter) selectable by its name."""
    _BACKENDS[backend.name] = backend


def spconv_available() -> bool:
    """Whether the spconv package can be imported."""
    try:
        import spconv.pytorch  # noqa: F401
    except ImportError:
        return False
    return True


def _triple(v: int | tuple[int, int, int]) -> tuple[int, int, int]:
    return (v, v, v) if isinstance(v, int) else (int(v[0]), int(v[1]), int(v[2]))


class SparseConv3d(nn.Module):
    """Sparse 3D convolution; `subm=True` keeps the input voxel set (submanifold, stride 1)."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | tuple[int, int, int],
        stride: int | tuple[int, int, int] = 1,
        padding: int | tuple[int, int, int] | None = None,
        subm: bool = False,
        bias: bool = False,
        backend: str = "torch",
    ) -> None:
        super().__init__()
        self.kernel_size = _triple(kernel_size)
        self.stride = _triple(stride)
        self.padding = _triple(padding) if padding is not None else tuple(k // 2 for k in self.kernel_size)
        self.subm = subm
        if subm and (self.stride != (1, 1, 1) or any(k % 2 == 0 for k in self.kernel_size)):
            raise ValueError("submanifold convolution needs stride 1 and odd kernel sizes")
        if subm:
            self.padding = tuple(k // 2 for k in self.kernel_size)
        self.backend_name = backend
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, *self.kernel_size))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))

    def forward(self, x: SparseTensor) -> SparseTensor:
        """Apply the convolution at the active voxels."""
        backend = get_backend(self.backend_name)
        return backend.conv(x, self.weight, self.bias, self.stride, self.padding, self.subm)

    def extra_repr(self) -> str:
        """Channels, kernel and kind in the module's printout."""
        kind = "subm" if self.subm else f"stride={self.stride}"
        return f"{self.weight.shape[1]}, {self.weight.shape[0]}, kernel={self.kernel_size}, {kind}"
