"""Error statistics of pose estimates against ground truth: the paper's Tables I/II, RMSE, MAE, p95.

Poses are T_world_vehicle with quaternions in (x, y, z, w) order. Errors are:

- translation: Euclidean distance of the positions (m), and the signed per-axis differences
  estimate − truth in the world frame (x, y, z);
- rotation: the angle of the relative rotation R_truthᵀ·R_estimate (deg), which does not change when a
  quaternion's sign flips; and the per-axis differences of the ZYX Euler angles (yaw about z, pitch about
  y, roll about x) wrapped into [-180, 180), so 179° against -179° is a 2° yaw error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from unloc_core import geometry

AXES: tuple[str, ...] = ("x", "y", "z", "yaw", "roll", "pitch")
"""Per-axis error columns in the order of the paper's Apollo-SouthBay and Perth-WA tables."""


@dataclass(frozen=True)
class PoseErrors:
    """Per-sample errors of one estimate stream: translation (m), rotation (deg), signed per-axis errors."""

    timestamps_ns: np.ndarray  # (N,) int64
    translation_m: np.ndarray  # (N,)
    rotation_deg: np.ndarray  # (N,)
    axis: np.ndarray  # (N, 6): dx, dy, dz (m), dyaw, droll, dpitch (deg), see AXES

    def __len__(self) -> int:
        return int(self.translation_m.shape[0])


@dataclass(frozen=True)
class Summary:
    """Mean, median, p95, RMSE and maximum of one non-negative error series."""

    mean: float
    median: float
    p95: float
    rmse: float
    max: float

    def to_dict(self) -> dict[str, float]:
        """Plain floats for JSON."""
        return {"mean": self.mean, "median": self.median, "p95": self.p95, "rmse": self.rmse, "max": self.max}


@dataclass(frozen=True)
class ErrorStats:
    """Statistics of one combination: Tables I/II (mean), the Apollo table (RMSE) and Perth-WA (MAE)."""

    count: int
    translation_m: Summary
    rotation_deg: Summary
    rmse_axis: dict[str, float]
    mae_axis: dict[str, float]

    @property
    def rmse_translation(self) -> float:
        """The Apollo table's `Trans` column: the mean of the x, y, z RMSE (m)."""
        return float(np.mean([self.rmse_axis[a] for a in AXES[:3]]))

    @property
    def rmse_rotation(self) -> float:
        """The Apollo table's `Rot` column: the mean of the yaw, roll, pitch RMSE (deg)."""
        return float(np.mean([self.rmse_axis[a] for a in AXES[3:]]))

    @property
    def mae_translation(self) -> float:
        """The Perth-WA table's `Trans` column: the mean of the x, y, z MAE (m)."""
        return float(np.mean([self.mae_axis[a] for a in AXES[:3]]))

    @property
    def mae_rotation(self) -> float:
        """The Perth-WA table's `Rot` column: the mean of the yaw, roll, pitch MAE (deg)."""
        return float(np.mean([self.mae_axis[a] for a in AXES[3:]]))

    def to_dict(self) -> dict[str, object]:
        """JSON-ready dictionary with every figure of the report."""
        return {
            "count": self.count,
            "translation_m": self.translation_m.to_dict(),
            "rotation_deg": self.rotation_deg.to_dict(),
            "rmse_axis": dict(self.rmse_axis),
            "mae_axis": dict(self.mae_axis),
            "rmse_translation_m": self.rmse_translation,
            "rmse_rotation_deg": self.rmse_rotation,
            "mae_translation_m": self.mae_translation,
            "mae_rotation_deg": self.mae_rotation,
        }


def _as_quats(q: np.ndarray, name: str) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 4:
        raise ValueError(f"{name} must be (N, 4) quaternions x, y, z, w; got shape {q.shape}")
    norms = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(~np.isfinite(norms) | (norms < 1e-12))
    if bad.size:
        raise ValueError(f"{name} row {int(bad[0])}: quaternion is zero or not finite")
    return q / norms[:, None]


def _as_points(t: np.ndarray, name: str) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 2 or t.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3) positions; got shape {t.shape}")
    return t


def wrap_deg(angle: np.ndarray) -> np.ndarray:
    """Wrap angles in degrees into [-180, 180)."""
    return (np.asarray(angle, dtype=np.float64) + 180.0) % 360.0 - 180.0


def euler_zyx_deg(q_xyzw: np.ndarray) -> np.ndarray:
    """Yaw (z), roll (x), pitch (y) in degrees of quaternions, for R = Rz(yaw)·Ry(pitch)·Rx(roll); (N, 3)."""
    q = _as_quats(q_xyzw, "quaternions")
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    return np.degrees(np.stack([yaw, roll, pitch], axis=1))


def rotation_error_deg(q_true: np.ndarray, q_est: np.ndarray) -> np.ndarray:
    """Angle of the rotation between two orientations (deg), the same for q and -q; checks the input."""
    return geometry.rotation_error_deg(_as_quats(q_est, "estimate quaternions"),
                                       _as_quats(q_true, "truth quaternions"))


def pose_errors(
    t_true: np.ndarray,
    q_true: np.ndarray,
    t_est: np.ndarray,
    q_est: np.ndarray,
    timestamps_ns: np.ndarray | None = None,
) -> PoseErrors:
    """Per-sample errors of estimates against truth; arrays are (N, 3) positions and (N, 4) quaternions."""
    tt = _as_points(t_true, "truth positions")
    te = _as_points(t_est, "estimate positions")
    qt = _as_quats(q_true, "truth quaternions")
    qe = _as_quats(q_est, "estimate quaternions")
    n = tt.shape[0]
    if not (te.shape[0] == qt.shape[0] == qe.shape[0] == n):
        raise ValueError(
            f"truth and estimate differ in length: {n} / {qt.shape[0]} truth, "
            f"{te.shape[0]} / {qe.shape[0]} estimate"
        )
    if timestamps_ns is None:
        stamps = np.arange(n, dtype=np.int64)
    else:
        stamps = np.asarray(timestamps_ns, dtype=np.int64)
        if stamps.shape != (n,):
            raise ValueError(f"timestamps must be ({n},); got shape {stamps.shape}")
    d_angles = wrap_deg(euler_zyx_deg(qe) - euler_zyx_deg(qt))
    axis = np.concatenate([te - tt, d_angles], axis=1)
    return PoseErrors(
        timestamps_ns=stamps,
        translation_m=np.linalg.norm(te - tt, axis=1),
        rotation_deg=rotation_error_deg(qt, qe),
        axis=axis,
    )


def summarize(values: np.ndarray) -> Summary:
    """Mean, median, p95 (linear interpolation between order statistics), RMSE and max of a series."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        raise ValueError("no errors to summarize (empty series)")
    return Summary(
        mean=float(np.mean(v)),
        median=float(np.median(v)),
        p95=float(np.percentile(v, 95.0)),
        rmse=float(np.sqrt(np.mean(v * v))),
        max=float(np.max(v)),
    )


def error_stats(errors: PoseErrors) -> ErrorStats:
    """All statistics of one combination's errors; ValueError when there are none."""
    if len(errors) == 0:
        raise ValueError("no samples: cannot compute error statistics")
    ax = errors.axis
    rmse = np.sqrt(np.mean(ax * ax, axis=0))
    mae = np.mean(np.abs(ax), axis=0)
    return ErrorStats(
        count=len(errors),
        translation_m=summarize(errors.translation_m),
        rotation_deg=summarize(errors.rotation_deg),
        rmse_axis={a: float(rmse[i]) for i, a in enumerate(AXES)},
        mae_axis={a: float(mae[i]) for i, a in enumerate(AXES)},
    )


def interpolate_poses(
    times_ns: np.ndarray, positions: np.ndarray, quats_xyzw: np.ndarray, query_ns: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Truth at query times: linear position, slerp rotation; returns (positions, quats, inside mask).

    Queries outside [first, last] truth time are clamped to the end poses and marked False in the mask.
    """
    t = np.asarray(times_ns, dtype=np.int64)
    p = _as_points(positions, "truth positions")
    q = _as_quats(quats_xyzw, "truth quaternions")
    if t.size == 0:
        raise ValueError("no truth poses to interpolate")
    if np.any(np.diff(t) < 0):
        order = np.argsort(t, kind="stable")
        t, p, q = t[order], p[order], q[order]
    qn = np.asarray(query_ns, dtype=np.int64)
    inside = (qn >= t[0]) & (qn <= t[-1])
    if t.size == 1:
        return np.repeat(p, qn.size, axis=0), np.repeat(q, qn.size, axis=0), inside
    pos, quat = geometry.interpolate_sorted(t, p, q, qn)
    return pos, quat, inside
