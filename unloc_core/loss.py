"""The learned-weight L1 pose loss: exp(-s_t)·|t - t'| + s_t + exp(-s_r)·|r - r'| + s_r."""

from __future__ import annotations

import torch
from torch import nn


class PoseLoss(nn.Module):
    """L1 translation and log-quaternion terms balanced by learned s_t (start 0) and s_r (start -3).

    The paper prints the exponent without the minus sign; with it as printed the loss has no minimum
    (DESIGN.md, "Model decisions").
    """

    def __init__(self, s_t: float = 0.0, s_r: float = -3.0) -> None:
        super().__init__()
        self.s_t = nn.Parameter(torch.tensor(float(s_t)))
        self.s_r = nn.Parameter(torch.tensor(float(s_r)))

    def forward(self, t_pred: torch.Tensor, q_pred: torch.Tensor, t_true: torch.Tensor,
                q_true: torch.Tensor) -> torch.Tensor:
        """Mean-absolute translation and rotation errors, weighted; q_* are log-quaternions."""
        lt = (t_pred - t_true).abs().mean()
        lr = (q_pred - q_true).abs().mean()
        return torch.exp(-self.s_t) * lt + self.s_t + torch.exp(-self.s_r) * lr + self.s_r

    def total(self, outputs: dict[str, tuple[torch.Tensor, torch.Tensor]], t_true: torch.Tensor,
              q_true: torch.Tensor) -> torch.Tensor:
        """Sum of the loss over every sensor in `outputs` (all share the group's ground truth)."""
        if not outputs:
            raise ValueError("empty sensor set: no outputs to compute a loss for")
        return sum((self(t, q, t_true, q_true) for t, q in outputs.values()), start=t_true.new_zeros(()))


def quat_to_logq_torch(q_xyzw: torch.Tensor) -> torch.Tensor:
    """Torch log-quaternion of (…, 4) x y z w quaternions, first flipped to w ≥ 0 (unique)."""
    q = q_xyzw / q_xyzw.norm(dim=-1, keepdim=True)
    q = torch.where(q[..., 3:4] < 0, -q, q)
    v = q[..., :3]
    vn = v.norm(dim=-1, keepdim=True)
    angle = torch.acos(q[..., 3:4].clamp(-1.0, 1.0))
    scale = torch.where(vn > 1e-9, angle / vn.clamp(min=1e-12), torch.ones_like(vn))
    return v * scale


def logq_to_quat_torch(logq: torch.Tensor) -> torch.Tensor:
    """Torch inverse of quat_to_logq_torch: (…, 3) → (…, 4) x y z w unit quaternions."""
    n = logq.norm(dim=-1, keepdim=True)
    sinc = torch.where(n > 1e-9, torch.sin(n) / n.clamp(min=1e-12), 1.0 - n * n / 6.0)
    q = torch.cat([logq * sinc, torch.cos(n)], dim=-1)
    return q / q.norm(dim=-1, keepdim=True)
