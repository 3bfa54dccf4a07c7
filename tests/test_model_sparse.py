"""Sparse convolution equals torch.nn.functional.conv3d on the densified input, forward and gradients."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from unloc_core.sparse import SparseConv3d, SparseTensor, build_rulebook, get_backend


def _random_sparse(batch: int, shape: tuple[int, int, int], c: int, density: float,
                   seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    dense = torch.randn((batch, c, *shape), generator=gen, dtype=torch.float64)
    mask = torch.rand((batch, 1, *shape), generator=gen) < density
    return dense * mask


@pytest.mark.parametrize(
    ("kernel", "stride", "subm"),
    [((3, 3, 3), 1, True), ((1, 3, 3), 1, True), ((3, 1, 3), 1, True),
     ((3, 3, 3), (2, 2, 2), False), ((3, 3, 3), (2, 2, 1), False),
     ((3, 3, 3), (3, 2, 1), False), ((3, 3, 3), (4, 1, 2), False)],  # a stride 3 divides, 2 and 4 shift
)
def test_sparse_conv_matches_dense_conv3d(kernel: tuple[int, int, int], stride: object, subm: bool) -> None:
    shape = (9, 7, 6)
    dense = _random_sparse(2, shape, 4, 0.25, seed=sum(kernel))
    x_dense = dense.clone().requires_grad_(True)
    sp = SparseTensor.from_dense(dense)
    feats = sp.features.clone().requires_grad_(True)
    sp = sp.replace_features(feats)
    conv = SparseConv3d(4, 5, kernel, stride=stride, subm=subm, bias=True).double()
    with torch.no_grad():
        conv.bias.copy_(torch.randn(5, dtype=torch.float64))
    y = conv(sp)
    pad = tuple(k // 2 for k in kernel) if subm else (1, 1, 1)
    ref = F.conv3d(x_dense, conv.weight, None, stride=conv.stride, padding=pad)
    idx = y.indices
    ref_at = ref.permute(0, 2, 3, 4, 1)[idx[:, 0], idx[:, 1], idx[:, 2], idx[:, 3]] + conv.bias
    torch.testing.assert_close(y.features, ref_at, rtol=1e-10, atol=1e-10)
    if subm:
        assert torch.equal(y.indices, sp.indices)
    else:
        # every other output site sees no active input: the dense output is exactly zero there
        reach = F.conv3d((dense.abs().sum(1, keepdim=True) > 0).double(), torch.ones(1, 1, *kernel,
                         dtype=torch.float64), stride=conv.stride, padding=pad) > 0
        assert int(reach.sum()) == len(y.features)
        assert tuple(y.spatial_shape) == tuple(ref.shape[2:])
    # gradients through a random projection of the active outputs
    gen = torch.Generator().manual_seed(7)
    proj = torch.randn(y.features.shape, generator=gen, dtype=torch.float64)
    (y.features * proj).sum().backward()
    gw_sparse = conv.weight.grad.clone()
    gb_sparse = conv.bias.grad.clone()
    conv.weight.grad = None
    g_dense = torch.zeros_like(ref)
    g_dense.permute(0, 2, 3, 4, 1)[idx[:, 0], idx[:, 1], idx[:, 2], idx[:, 3]] = proj
    (ref * g_dense).sum().backward()
    torch.testing.assert_close(gw_sparse, conv.weight.grad, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(gb_sparse, proj.sum(0), rtol=1e-9, atol=1e-9)
    si = sp.indices
    gx_ref = x_dense.grad.permute(0, 2, 3, 4, 1)[si[:, 0], si[:, 1], si[:, 2], si[:, 3]]
    torch.testing.assert_close(feats.grad, gx_ref, rtol=1e-9, atol=1e-9)


def test_rulebook_is_cached_and_dense_round_trip() -> None:
    dense = _random_sparse(3, (5, 5, 4), 2, 0.3, seed=3)
    sp = SparseTensor.from_dense(dense)
    torch.testing.assert_close(sp.dense(), dense)
    rb1 = build_rulebook(sp, (3, 3, 3), (1, 1, 1), (1, 1, 1), True)
    # the centre offset of a submanifold 3x3x3 kernel maps every voxel to itself
    assert torch.equal(rb1.fwd[:, 13], torch.arange(len(sp.features)))
    conv = SparseConv3d(2, 2, 3, subm=True).double()
    conv(sp)
    assert len(sp.cache) == 1
    conv(sp.replace_features(sp.features * 2))
    assert len(sp.cache) == 1


def test_unknown_backend_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match=r"spconv not installed|no adapter"):
        get_backend("spconv")
    with pytest.raises(ValueError, match="unknown sparse backend"):
        get_backend("cuda-magic")
