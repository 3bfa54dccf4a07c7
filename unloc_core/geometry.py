"""SE(3) poses, quaternions (x, y, z, w), log-quaternions, interpolation and pose errors.

Conventions: quaternions are (x, y, z, w) at every public function (Foxglove's and scipy's order);
Euler angles are Oxford's (roll, pitch, yaw) with R = Rz(yaw)·Ry(pitch)·Rx(roll); a pose is either a
4×4 matrix T (p_parent = T·p_child) or a (position (3,), quaternion (4,)) pair. Every function accepts
a single value or a leading batch dimension.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12
_GIMBAL = 1e-9
"""cos(pitch) below which roll and yaw turn about one axis: yaw is then set to 0."""


def _as2d(a: np.ndarray, width: int, name: str) -> tuple[np.ndarray, bool]:
    """Return (array as (N, width) float64, whether the input was a single row)."""
    arr = np.asarray(a, dtype=np.float64)
    single = arr.ndim == 1
    arr = np.atleast_2d(arr)
    if arr.shape[-1] != width or arr.ndim != 2:
        raise ValueError(f"{name}: expected shape ({width},) or (N, {width}), got {np.shape(a)}")
    return arr, single


def _out(arr: np.ndarray, single: bool) -> np.ndarray:
    return arr[0] if single else arr


def euler_to_quat(rpy: np.ndarray) -> np.ndarray:
    """Oxford (roll, pitch, yaw) in rad, R = Rz·Ry·Rx, to a unit quaternion (x, y, z, w)."""
    arr, single = _as2d(rpy, 3, "rpy")
    cr, cp, cy = np.cos(arr / 2).T
    sr, sp, sy = np.sin(arr / 2).T
    q = np.stack([sr * cp * cy - cr * sp * sy,
                  cr * sp * cy + sr * cp * sy,
                  cr * cp * sy - sr * sp * cy,
                  cr * cp * cy + sr * sp * sy], axis=1)
    return _out(q, single)


def quat_to_euler(quat_xyzw: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) to Oxford (roll, pitch, yaw) in rad."""
    arr, single = _as2d(quat_xyzw, 4, "quaternion")
    return _out(_matrix_to_euler(_quat_to_matrix(arr)), single)


def se3_from_xyzrpy(xyzrpy: np.ndarray) -> np.ndarray:
    """(x, y, z, roll, pitch, yaw) → 4×4 SE(3) matrix, as the Oxford SDK's build_se3_transform."""
    arr, single = _as2d(xyzrpy, 6, "xyzrpy")
    out = np.tile(np.eye(4), (arr.shape[0], 1, 1))
    out[:, :3, :3] = _euler_to_matrix(arr[:, 3:])
    out[:, :3, 3] = arr[:, :3]
    return out[0] if single else out


def xyzrpy_from_se3(T: np.ndarray) -> np.ndarray:
    """4×4 SE(3) matrix → (x, y, z, roll, pitch, yaw)."""
    mats = np.asarray(T, dtype=np.float64)
    single = mats.ndim == 2
    mats = mats.reshape(-1, 4, 4)
    out = np.concatenate([mats[:, :3, 3], _matrix_to_euler(mats[:, :3, :3])], axis=1)
    return _out(out, single)


def pose_to_matrix(position: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """(position, quaternion x y z w) → 4×4 SE(3) matrix (batched if the inputs are)."""
    pos, single = _as2d(position, 3, "position")
    q, _ = _as2d(quat_xyzw, 4, "quaternion")
    if q.shape[0] != pos.shape[0]:
        raise ValueError(f"position/quaternion batch sizes differ: {pos.shape[0]} vs {q.shape[0]}")
    out = np.tile(np.eye(4), (pos.shape[0], 1, 1))
    out[:, :3, :3] = _quat_to_matrix(q)
    out[:, :3, 3] = pos
    return out[0] if single else out


def matrix_to_pose(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """4×4 SE(3) matrix → (position (3,), quaternion (x, y, z, w) with w ≥ 0)."""
    mats = np.asarray(T, dtype=np.float64)
    single = mats.ndim == 2
    mats = mats.reshape(-1, 4, 4)
    q = canonical_quat(_matrix_to_quat(mats[:, :3, :3]))
    return _out(mats[:, :3, 3].copy(), single), _out(q, single)


def _euler_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """(N, 3) roll, pitch, yaw → (N, 3, 3) Rz(yaw)·Ry(pitch)·Rx(roll), by way of the quaternion."""
    return _quat_to_matrix(euler_to_quat(rpy), normalise=False)


def _nearest_rotation(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) matrices, each whose R·Rᵀ is off the identity by more than 1e-12 replaced by the nearest
    rotation (U·Vᵀ of its SVD), as scipy does; KITTI's poses, say, are orthogonal to about 1e-6."""
    det = np.linalg.det(R)
    if np.any(det <= 0):
        bad = int(np.flatnonzero(det <= 0)[0])
        raise ValueError(f"rotation matrix {bad} has a non-positive determinant (a reflection or singular)")
    off = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)) > 1e-12 + 1e-5 * np.eye(3)
    skew = off.any(axis=(1, 2))
    if not skew.any():
        return R
    u, _, vt = np.linalg.svd(R[skew])
    out = R.copy()
    out[skew] = u @ vt
    return out


def _matrix_to_euler(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations → (N, 3) roll, pitch, yaw; at pitch ±90° yaw is 0 and roll takes the turn."""
    R = _nearest_rotation(R)
    cos_pitch = np.hypot(R[:, 0, 0], R[:, 1, 0])
    pitch = np.arctan2(-R[:, 2, 0], cos_pitch)
    lock = cos_pitch < _GIMBAL
    roll = np.where(lock, np.arctan2(-R[:, 1, 2], R[:, 1, 1]), np.arctan2(R[:, 2, 1], R[:, 2, 2]))
    yaw = np.where(lock, 0.0, np.arctan2(R[:, 1, 0], R[:, 0, 0]))
    return np.stack([roll, pitch, yaw], axis=1)


def _quat_to_matrix(q: np.ndarray, normalise: bool = True) -> np.ndarray:
    """(N, 4) quaternions (x, y, z, w) → (N, 3, 3) rotation matrices.

    The terms are grouped as w² + x² − y² − z² (not 1 − 2(y² + z²)) so that the matrices equal scipy's
    `as_matrix` to the bit: files converted before and after the project dropped scipy here are the same.
    """
    x, y, z, w = (_unit(q) if normalise else q).T
    xx, yy, zz, ww = x * x, y * y, z * z, w * w
    xy, xz, yz, xw, yw, zw = x * y, x * z, y * z, x * w, y * w, z * w
    return np.stack([
        np.stack([xx - yy - zz + ww, 2 * (xy - zw), 2 * (xz + yw)], axis=1),
        np.stack([2 * (xy + zw), -xx + yy - zz + ww, 2 * (yz - xw)], axis=1),
        np.stack([2 * (xz - yw), 2 * (yz + xw), -xx - yy + zz + ww], axis=1),
    ], axis=1)


def _matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations → (N, 4) unit quaternions (x, y, z, w), sign unspecified.

    Each is read from whichever of w, x, y, z is largest (its trace or a diagonal term), so that no
    precision is lost near 180°; the quaternions equal those of scipy's `from_matrix` to the bit.
    """
    R = _nearest_rotation(R)
    diag = np.stack([R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], axis=1)
    trace = diag.sum(axis=1)
    pick = np.argmax(np.concatenate([diag, trace[:, None]], axis=1), axis=1)
    q = np.empty((R.shape[0], 4))
    w_big = pick == 3
    Rw = R[w_big]
    q[w_big] = np.stack([Rw[:, 2, 1] - Rw[:, 1, 2], Rw[:, 0, 2] - Rw[:, 2, 0], Rw[:, 1, 0] - Rw[:, 0, 1],
                         1 + trace[w_big]], axis=1)
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        rows = pick == i
        Ri = R[rows]
        q[rows, i] = 1 - trace[rows] + 2 * Ri[:, i, i]
        q[rows, j] = Ri[:, j, i] + Ri[:, i, j]
        q[rows, k] = Ri[:, k, i] + Ri[:, i, k]
        q[rows, 3] = Ri[:, k, j] - Ri[:, j, k]
    return _unit(q)


def invert_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of an SE(3) matrix (or a batch), using Rᵀ rather than a general inverse."""
    mats = np.asarray(T, dtype=np.float64)
    R = mats[..., :3, :3]
    t = mats[..., :3, 3]
    out = np.zeros_like(mats)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def relative_pose(T_w_a: np.ndarray, T_w_b: np.ndarray) -> np.ndarray:
    """T_a_b = inv(T_w_a)·T_w_b: the pose of b in the frame of a."""
    return invert_se3(T_w_a) @ np.asarray(T_w_b, dtype=np.float64)


def _unit(q: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions divided by their norms; ValueError for a zero or non-finite one."""
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    if np.any(norm < _EPS) or not np.all(np.isfinite(q)):
        raise ValueError("quaternion with zero norm or non-finite values")
    return q / norm


def canonical_quat(quat_xyzw: np.ndarray) -> np.ndarray:
    """Normalise quaternions and flip them into the w ≥ 0 hemisphere (q and -q are one rotation)."""
    q, single = _as2d(quat_xyzw, 4, "quaternion")
    q = _unit(q)
    q = np.where(q[:, 3:4] < 0, -q, q)
    return _out(q, single)


def quat_to_logq(quat_xyzw: np.ndarray) -> np.ndarray:
    """Log-quaternion (MapNet): log q = v/‖v‖ · arccos(w) of the w ≥ 0 unit quaternion; 3 values."""
    q, single = _as2d(canonical_quat(quat_xyzw), 4, "quaternion")
    v = q[:, :3]
    w = np.clip(q[:, 3], -1.0, 1.0)
    vn = np.linalg.norm(v, axis=1)
    angle = np.arccos(w)
    # angle / sin(angle) → 1 as the rotation vanishes; ‖v‖ = sin(angle) for a unit quaternion.
    scale = np.where(vn > 1e-9, angle / np.maximum(vn, _EPS), 1.0)
    return _out(v * scale[:, None], single)


def logq_to_quat(logq: np.ndarray) -> np.ndarray:
    """Inverse of quat_to_logq: exp(u) = (sin‖u‖ · u/‖u‖, cos‖u‖) as (x, y, z, w)."""
    u, single = _as2d(logq, 3, "log-quaternion")
    n = np.linalg.norm(u, axis=1)
    sinc = np.where(n > 1e-9, np.sin(n) / np.maximum(n, _EPS), 1.0 - n * n / 6.0)
    q = np.concatenate([u * sinc[:, None], np.cos(n)[:, None]], axis=1)
    return _out(q / np.linalg.norm(q, axis=1, keepdims=True), single)


def slerp(q0: np.ndarray, q1: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Spherical interpolation of (N, 4) unit quaternion pairs at fractions alpha (N,), the shorter arc."""
    a = np.asarray(q0, np.float64)
    b = np.asarray(q1, np.float64)
    u = np.asarray(alpha, np.float64)[:, None]
    dot = np.sum(a * b, axis=1, keepdims=True)
    b = np.where(dot < 0.0, -b, b)
    theta = np.arccos(np.clip(np.abs(dot), -1.0, 1.0))
    sin = np.sin(theta)
    near = sin < 1e-9
    safe = np.where(near, 1.0, sin)
    wa = np.where(near, 1.0 - u, np.sin((1.0 - u) * theta) / safe)
    wb = np.where(near, u, np.sin(u * theta) / safe)
    out = wa * a + wb * b
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def interpolate_sorted(times: np.ndarray, positions: np.ndarray, quats_xyzw: np.ndarray,
                       query_times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear position and slerp rotation at query times (N,) between sorted poses (≥ 2), queries
    clamped to the ends. The fraction comes from integer differences, so int64 nanoseconds keep their
    precision."""
    t = np.asarray(times)
    tq = np.asarray(query_times)
    hi = np.clip(np.searchsorted(t, tq, side="right"), 1, t.size - 1)
    lo = hi - 1
    span = (t[hi] - t[lo]).astype(np.float64)
    alpha = np.where(span > 0, (tq - t[lo]).astype(np.float64) / np.where(span > 0, span, 1.0), 0.0)
    alpha = np.clip(alpha, 0.0, 1.0)
    p = np.asarray(positions, np.float64)
    q = np.asarray(quats_xyzw, np.float64)
    return p[lo] + alpha[:, None] * (p[hi] - p[lo]), slerp(q[lo], q[hi], alpha)


def interpolate_poses(
    times: np.ndarray, positions: np.ndarray, quats_xyzw: np.ndarray, query_times: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Poses at query_times: linear position, slerp rotation (w ≥ 0).

    times must be strictly increasing; queries outside [times[0], times[-1]] raise ValueError.
    """
    t = np.asarray(times)
    tq = np.asarray(query_times)
    single = tq.ndim == 0
    tq = np.atleast_1d(tq)
    pos, _ = _as2d(positions, 3, "positions")
    q, _ = _as2d(quats_xyzw, 4, "quaternions")
    if t.ndim != 1 or len(t) != len(pos) or len(t) != len(q):
        raise ValueError(f"times, positions, quaternions lengths differ: {len(t)}, {len(pos)}, {len(q)}")
    if len(t) < 2:
        raise ValueError("need at least two poses to interpolate")
    if np.any(np.diff(t) <= 0):
        bad = int(np.argmax(np.diff(t) <= 0)) + 1
        raise ValueError(f"pose times not strictly increasing at index {bad}")
    if tq.min() < t[0] or tq.max() > t[-1]:
        raise ValueError(
            f"query time outside the pose range [{t[0]}, {t[-1]}]: {tq.min()}..{tq.max()}"
        )
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    out_pos, out_q = interpolate_sorted(t, pos, q, tq)
    out_q = canonical_quat(out_q)
    if single:
        return out_pos[0], out_q[0]
    return out_pos, out_q


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a·b of (..., 4) x, y, z, w quaternions (b's rotation applied first)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def translation_error(p: np.ndarray, p_true: np.ndarray) -> np.ndarray:
    """Euclidean distance in metres between positions (batched)."""
    return np.linalg.norm(np.asarray(p, np.float64) - np.asarray(p_true, np.float64), axis=-1)


def rotation_error_deg(q: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """Rotation error in degrees: 2·acos|⟨q, q'⟩| of the normalised quaternions (batched)."""
    a = np.asarray(q, np.float64)
    b = np.asarray(q_true, np.float64)
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    dot = np.clip(np.abs(np.sum(a * b, axis=-1)), 0.0, 1.0)
    return np.degrees(2.0 * np.arccos(dot))


def quat_mean(quats_xyzw: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Mean rotation of several quaternions: align them to the hemisphere of the first (or the most
    weighted) one, average, normalise."""
    q, _ = _as2d(quats_xyzw, 4, "quaternions")
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w = np.ones(len(q)) if weights is None else np.asarray(weights, np.float64)
    signs = np.where(q @ q[int(np.argmax(w))] < 0, -1.0, 1.0)
    q = q * signs[:, None]
    mean = (q * w[:, None]).sum(axis=0)
    return canonical_quat(mean)


def fuse_poses(positions: np.ndarray, quats_xyzw: np.ndarray, t_weights: np.ndarray | None = None,
               r_weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Late fusion of several sensors' poses: (weighted) mean position, aligned (weighted) quaternion mean.

    Without weights it is DESIGN.md's equal average; weights need not sum to one.
    """
    pos = np.average(np.asarray(positions, np.float64), axis=0, weights=t_weights)
    return pos, quat_mean(quats_xyzw, r_weights)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4×4 SE(3) matrix to (N, 3) points: p' = R·p + t."""
    T = np.asarray(T, np.float64)
    pts = np.asarray(points, np.float64)
    return pts @ T[:3, :3].T + T[:3, 3]
