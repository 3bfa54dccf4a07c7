"""A faster sparse convolution backend: per kernel offset, gather the input rows that have a neighbour
there, one GEMM with that offset's weight, scatter-add into the output rows (gather–GEMM–scatter).

The default backend (`unloc_core.sparse.TorchRulebookBackend`) multiplies every output row with all K
offsets, a missing neighbour contributing a row of zeros; in a LiDAR scan most of a voxel's 27 (or 9)
neighbours are empty, so this one does only the products of existing pairs, as spconv's native
algorithm does. It uses the same rulebook (same cache key, so the two share it), and autograd makes
the backward pass (the scatter's gradient is a gather). The scatter adds in another order than the
reference's matmul sums, so results agree to float rounding (exactly for integer-valued inputs), and
on CUDA the scatter's atomic adds are not bitwise repeatable run to run.
"""

from __future__ import annotations

import torch

from unloc_core.sparse import (
    Rulebook,
    SparseTensor,
    cached_rulebook,
    conv_output,
    offset_weights,
    register_backend,
)


def offset_pairs(rb: Rulebook) -> list[tuple[int, torch.Tensor, torch.Tensor]]:
    """(offset k, input rows, output rows) for every offset with at least one pair; cached on `rb`."""
    cached = getattr(rb, "_pairs", None)
    if cached is not None:
        return cached
    fwd = rb.fwd
    pairs = []
    with torch.no_grad():
        valid = fwd != rb.n_in
        counts = valid.sum(dim=0).tolist()
        for k, n in enumerate(counts):
            if n:
                out_rows = valid[:, k].nonzero().squeeze(1)
                pairs.append((k, fwd[out_rows, k], out_rows))
    rb._pairs = pairs  # type: ignore[attr-defined]
    return pairs


class GatherScatterBackend:
    """Gather–GEMM–scatter over the rulebook's existing pairs; any device."""

    name = "gather_scatter"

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
        w = offset_weights(weight)
        feats = x.features
        parts = [(out_rows, feats.index_select(0, in_rows) @ w[k])
                 for k, in_rows, out_rows in offset_pairs(rb)]
        dtype = parts[0][1].dtype if parts else torch.promote_types(feats.dtype, w.dtype)
        out = feats.new_zeros((len(rb.fwd), int(weight.shape[0])), dtype=dtype)
        for out_rows, values in parts:
            out.index_add_(0, out_rows, values)
        return conv_output(x, rb, out, bias, subm)


register_backend(GatherScatterBackend())
