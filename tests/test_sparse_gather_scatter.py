"""The gather–GEMM–scatter sparse backend equals the reference backend: exactly on integer-valued inputs
(every sum exact in any order), to rounding on random ones; forward, gradients, strided and submanifold,
and through the whole LiDAR stream."""

from __future__ import annotations

import pytest
import torch

from tools.fixtures.sample_mcap import TINY_CONFIG
from unloc_core.config import preset
from unloc_core.lidar_stream import LidarStream
from unloc_core.sparse import SparseConv3d, SparseTensor, get_backend

CASES = [((3, 3, 3), 1, True), ((1, 3, 3), 1, True), ((3, 1, 3), 1, True), ((3, 3, 3), (2, 2, 2), False),
         ((3, 3, 3), (2, 2, 1), False), ((3, 3, 3), (3, 2, 1), False)]


def _sparse(seed: int, integer: bool, dtype: torch.dtype) -> SparseTensor:
    gen = torch.Generator().manual_seed(seed)
    shape = (11, 9, 6)
    dense = (torch.randint(-3, 4, (2, 4, *shape), generator=gen).to(dtype) if integer
             else torch.randn((2, 4, *shape), generator=gen, dtype=dtype))
    mask = torch.rand((2, 1, *shape), generator=gen) < 0.2
    return SparseTensor.from_dense(dense * mask)


def _run(backend: str, x: SparseTensor, kernel, stride, subm, weight, bias, grad_seed: int):
    conv = SparseConv3d(4, 5, kernel, stride=stride, subm=subm, bias=True, backend=backend).to(weight.dtype)
    with torch.no_grad():
        conv.weight.copy_(weight)
        conv.bias.copy_(bias)
    feats = x.features.clone().requires_grad_(True)
    y = conv(SparseTensor(feats, x.indices, x.spatial_shape, x.batch_size))
    gen = torch.Generator().manual_seed(grad_seed)
    g = torch.randint(-2, 3, y.features.shape, generator=gen).to(y.features)
    (y.features * g).sum().backward()
    return y, feats.grad, conv.weight.grad, conv.bias.grad


@pytest.mark.parametrize(("kernel", "stride", "subm"), CASES)
def test_exactly_the_reference_on_integer_inputs(kernel, stride, subm) -> None:
    x = _sparse(sum(kernel), integer=True, dtype=torch.float32)
    gen = torch.Generator().manual_seed(5)
    weight = torch.randint(-2, 3, (5, 4, *kernel), generator=gen).float()
    bias = torch.randint(-2, 3, (5,), generator=gen).float()
    ref = _run("torch", x, kernel, stride, subm, weight, bias, 1)
    fast = _run("gather_scatter", x, kernel, stride, subm, weight, bias, 1)
    assert torch.equal(ref[0].indices, fast[0].indices)
    for a, b in zip((ref[0].features, *ref[1:]), (fast[0].features, *fast[1:]), strict=True):
        assert a.abs().sum() > 0 and torch.equal(a, b)


@pytest.mark.parametrize(("kernel", "stride", "subm"), CASES[::2])
def test_the_reference_to_rounding_on_random_inputs(kernel, stride, subm) -> None:
    x = _sparse(7, integer=False, dtype=torch.float64)
    gen = torch.Generator().manual_seed(3)
    weight, bias = torch.randn((5, 4, *kernel), generator=gen, dtype=torch.float64), torch.zeros(5).double()
    ref = _run("torch", x, kernel, stride, subm, weight, bias, 2)
    fast = _run("gather_scatter", x, kernel, stride, subm, weight, bias, 2)
    for a, b in zip((ref[0].features, *ref[1:]), (fast[0].features, *fast[1:]), strict=True):
        torch.testing.assert_close(b, a, rtol=1e-12, atol=1e-12)


def test_the_lidar_stream_gives_the_same_features_with_either_backend() -> None:
    torch.manual_seed(0)
    cfg = preset("small", **TINY_CONFIG)
    ref = LidarStream(cfg).double().eval()
    fast_cfg = type(cfg).from_dict({**cfg.to_dict(), "sparse_backend": "gather_scatter"})
    fast = LidarStream(fast_cfg).double().eval()
    fast.load_state_dict(ref.state_dict())
    assert any(m.backend_name == "gather_scatter" for m in fast.modules() if isinstance(m, SparseConv3d))
    gen = torch.Generator().manual_seed(1)
    n = 600
    gx, gy, gz = cfg.grid_size
    coords = torch.stack([torch.randint(0, size, (n,), generator=gen) for size in (2, gx, gy, gz)], 1)
    feats = torch.randn(n, 9, generator=gen, dtype=torch.float64)
    with torch.no_grad():
        a = ref(feats, coords, 2)
        b = fast(feats, coords, 2)
    torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-10)
    assert get_backend("gather_scatter").name == "gather_scatter"
