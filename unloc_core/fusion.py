"""How the selected sensors' poses become one: DESIGN.md's equal average, or a consensus weighted by each
sensor's held-out error, so that a sensor that localises badly on this frame does not count.

Held-out errors of retrieval and regression are heavy-tailed: most frames land near the truth and a few
land on another place altogether. A sensor's typical error is therefore its held-out *median* (the mean
measures how often it fails, not how close it lands when it does not). The weighted fusion finds the
largest set of sensors whose poses agree, two poses agreeing when they lie within `AGREE_C` times the
larger of their two median errors, and averages that set with inverse-variance weights 1/median²; the
sensors outside it do not count for this frame.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from unloc_core.geometry import fuse_poses

FUSION_MODES = ("auto", "mean", "weighted")
AGREE_C = 4.0  # two poses agree within this many (larger) held-out median errors
# Held-out errors below these count as these: a weight stays finite for a perfect validation.
_FLOOR_M, _FLOOR_DEG = 0.01, 0.01


@dataclass(frozen=True)
class Fusion:
    """Equal weights (no errors given) or the consensus fusion from each sensor's typical held-out
    translation (m) and rotation (deg) error: its median where the validation gives one, else its mean."""

    t_error_m: Mapping[str, float] = field(default_factory=dict)
    r_error_deg: Mapping[str, float] = field(default_factory=dict)
    source: str = ""

    @property
    def mode(self) -> str:
        """'mean' or 'weighted'."""
        return "weighted" if self.t_error_m else "mean"

    @classmethod
    def from_errors(cls, errors: Mapping[str, Mapping[str, float]], source: str = "") -> Fusion:
        """From the trainer's validation entries per sensor (t_median_m and r_median_deg, or for older
        checkpoints t_mean_m and r_mean_deg)."""

        def typical(e: Mapping[str, float], median: str, mean: str, floor: float) -> float:
            return max(float(e[median] if median in e else e[mean]), floor)

        return cls({s: typical(e, "t_median_m", "t_mean_m", _FLOOR_M) for s, e in errors.items()},
                   {s: typical(e, "r_median_deg", "r_mean_deg", _FLOOR_DEG) for s, e in errors.items()},
                   source)

    def fuse(self, names: Sequence[str], positions: np.ndarray, quats_xyzw: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        """One pose from the poses of `names` (rows of `positions` and `quats_xyzw`, in that order)."""
        if not self.t_error_m:
            return fuse_poses(positions, quats_xyzw)
        missing = [s for s in names if s not in self.t_error_m]
        if missing:
            raise ValueError(f"no held-out error for {', '.join(missing)}: cannot weight its pose")
        pos = np.asarray(positions, np.float64)
        et = np.array([self.t_error_m[s] for s in names])
        er = np.array([self.r_error_deg[s] for s in names])
        wt, wr = 1.0 / et**2, 1.0 / er**2
        agree = (np.linalg.norm(pos[:, None] - pos[None], axis=2)
                 <= AGREE_C * np.maximum(et[:, None], et[None, :]))
        # The largest agreeing set; among sets of one size, the most precise.
        best = int(np.argmax(agree.sum(axis=1) + (agree * wt).sum(axis=1) / (wt.sum() * 2.0)))
        inside = agree[best].astype(np.float64)
        return fuse_poses(pos, np.asarray(quats_xyzw, np.float64), wt * inside, wr * inside)

    def describe(self, sensors: Sequence[str] | None = None, labels: Mapping[str, str] | None = None) -> str:
        """One line for reports and status: the mode and each sensor's share of the translation and of
        the rotation when all agree (each weighted by its own held-out error); `labels` names the sensors
        (their short names), else their names."""
        if not self.t_error_m:
            return "mean (equal weights)"
        names = [s for s in (sensors or self.t_error_m) if s in self.t_error_m]

        def shares(errors: Mapping[str, float]) -> str:
            w = {s: 1.0 / errors[s] ** 2 for s in names}
            total = sum(w.values()) or 1.0
            return ", ".join(f"{(labels or {}).get(s, s)} {w[s] / total:.3f}" for s in names)

        source = f" ({self.source})" if self.source else ""
        return (f"weighted by held-out error{source}: translation {shares(self.t_error_m)}; "
                f"rotation {shares(self.r_error_deg)}")


def held_out_errors(meta: Mapping[str, Any], refined: bool = False
                    ) -> tuple[dict[str, dict[str, float]], str] | None:
    """The per-sensor validation errors of a checkpoint's last validated epoch, and where they came from;
    `refined`: those of the retrieval refinement (its place map's validation) instead."""
    if refined:
        found = meta.get("place_map_validation") or {}
        return (dict(found), "place-map validation") if found else None
    for entry in reversed(list(meta.get("history") or [])):
        validation = entry.get("validation") or {}
        if validation:
            where = "validation drives" if meta.get("val_files") else "held-out training samples"
            return dict(validation), f"{where}, epoch {entry.get('epoch', '?')}"
    return None


def choose_fusion(mode: str, meta: Mapping[str, Any], sensors: Sequence[str], where: str = "checkpoint",
                  refined: bool = False) -> Fusion:
    """The fusion for `mode`: 'mean'; 'weighted' (ValueError naming `where` without held-out errors of
    every sensor); 'auto': weighted when the checkpoint has them, else mean. `refined` weighs by the
    retrieval refinement's held-out errors."""
    if mode not in FUSION_MODES:
        raise ValueError(f"unknown fusion {mode!r}; expected one of {', '.join(FUSION_MODES)}")
    if mode == "mean":
        return Fusion()
    found = held_out_errors(meta, refined)
    missing = list(sensors) if found is None else [s for s in sensors if s not in found[0]]
    if missing:
        if mode == "auto":
            return Fusion()
        raise ValueError(f"{where}: weighted fusion needs the held-out error of every sensor; none for "
                         f"{', '.join(missing)} (train with --val or --holdout-every)")
    assert found is not None
    errors, source = found
    return Fusion.from_errors({s: errors[s] for s in sensors}, source)
