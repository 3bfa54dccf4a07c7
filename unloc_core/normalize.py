"""Pose normalisation: t_norm = (position - offset) / scale, kept in the checkpoint.

offset is the mean training position (3,); scale is one number for all three axes (the largest
per-axis standard deviation), so the normalised space stays isotropic and a translation error in it
maps back to metres by one factor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from unloc_core.geometry import canonical_quat, quat_to_logq


@dataclass(frozen=True)
class PoseNormalizer:
    """offset (3,) metres and scale (metres per unit) of the translation targets."""

    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    scale: float = 1.0

    def __post_init__(self) -> None:
        if len(self.offset) != 3 or not np.all(np.isfinite(self.offset)):
            raise ValueError(f"normaliser offset must be 3 finite numbers, got {self.offset}")
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"normaliser scale must be positive, got {self.scale}")

    @classmethod
    def fit(cls, positions: np.ndarray) -> PoseNormalizer:
        """Offset = mean position, scale = largest per-axis std (at least 1 mm)."""
        p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        if len(p) == 0 or not np.isfinite(p).all():
            raise ValueError("cannot fit a normaliser to an empty or non-finite set of positions")
        return cls(tuple(float(v) for v in p.mean(axis=0)), float(max(p.std(axis=0).max(), 1e-3)))

    def normalize(self, positions: np.ndarray) -> np.ndarray:
        """Metres → normalised translation."""
        return (np.asarray(positions, np.float64) - np.asarray(self.offset)) / self.scale

    def denormalize(self, t_norm: np.ndarray) -> np.ndarray:
        """Normalised translation → metres."""
        return np.asarray(t_norm, np.float64) * self.scale + np.asarray(self.offset)

    def targets(self, positions: np.ndarray, quats_xyzw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Training targets: (normalised translation, unique w ≥ 0 log-quaternion) as float32."""
        t = self.normalize(positions).astype(np.float32)
        lq = quat_to_logq(canonical_quat(quats_xyzw)).astype(np.float32)
        return t, lq

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly form for the checkpoint."""
        return {"offset": list(self.offset), "scale": self.scale}

    @classmethod
    def from_dict(cls, data: dict[str, object]) -> PoseNormalizer:
        """Inverse of to_dict."""
        try:
            offset = tuple(float(v) for v in data["offset"])  # type: ignore[union-attr]
            return cls(offset, float(data["scale"]))  # type: ignore[arg-type]
        except (KeyError, TypeError) as exc:
            raise ValueError(f"bad normaliser in checkpoint: {exc}") from None
