"""Geometry: Oxford Euler convention, quaternions, log-quaternion, interpolation, relative poses, errors."""

from __future__ import annotations

import numpy as np
import pytest

from unloc_core import geometry as g


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_se3_matches_rz_ry_rx_and_round_trips() -> None:
    xyzrpy = np.array([1.0, -2.0, 3.0, 0.1, -0.4, 2.5])
    T = g.se3_from_xyzrpy(xyzrpy)
    expected = _rz(2.5) @ _ry(-0.4) @ _rx(0.1)
    np.testing.assert_allclose(T[:3, :3], expected, atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [1.0, -2.0, 3.0])
    np.testing.assert_allclose(g.xyzrpy_from_se3(T), xyzrpy, atol=1e-12)
    # Oxford's velodyne_left extrinsic: mounted backwards, so x maps to about -x.
    Tv = g.se3_from_xyzrpy([-0.60072, -0.34077, -0.26837, -0.0053948, -0.041998, -3.1337])
    assert Tv[0, 0] < -0.99


def test_quaternion_matrix_round_trip_batched() -> None:
    rng = np.random.default_rng(0)
    rpy = rng.uniform(-1.2, 1.2, size=(20, 3))
    q = g.euler_to_quat(rpy)
    assert q.shape == (20, 4)
    pos = rng.normal(size=(20, 3))
    T = g.pose_to_matrix(pos, q)
    p2, q2 = g.matrix_to_pose(T)
    np.testing.assert_allclose(p2, pos, atol=1e-12)
    assert np.all(q2[:, 3] >= 0)
    assert np.all(g.rotation_error_deg(q, q2) < 1e-5)
    np.testing.assert_allclose(g.quat_to_euler(q), rpy, atol=1e-10)


def test_log_quaternion_round_trip_and_known_value() -> None:
    rng = np.random.default_rng(1)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    back = g.logq_to_quat(g.quat_to_logq(q))
    np.testing.assert_allclose(back, g.canonical_quat(q), atol=1e-10)
    # 90° about z: q = (0, 0, sin 45°, cos 45°), log q = (0, 0, π/4).
    lq = g.quat_to_logq(np.array([0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)]))
    np.testing.assert_allclose(lq, [0.0, 0.0, np.pi / 4], atol=1e-12)
    # -q is the same rotation and gets the same (w >= 0) log.
    np.testing.assert_allclose(g.quat_to_logq(-q[:5]), g.quat_to_logq(q[:5]), atol=1e-12)
    np.testing.assert_allclose(g.quat_to_logq([0, 0, 0, 1.0]), [0, 0, 0])
    np.testing.assert_allclose(g.logq_to_quat([0, 0, 0.0]), [0, 0, 0, 1.0])


def test_interpolation_linear_position_slerp_true_division() -> None:
    t0 = 1_547_131_046_000_000_000
    times = np.array([t0, t0 + 1_000_000_000], dtype=np.int64)
    pos = np.array([[0.0, 0.0, 0.0], [10.0, -4.0, 2.0]])
    q = g.euler_to_quat(np.array([[0, 0, 0.0], [0, 0, 1.0]]))
    p, qi = g.interpolate_poses(times, pos, q, np.array([t0 + 250_000_000, t0 + 999_999_000]))
    np.testing.assert_allclose(p[0], [2.5, -1.0, 0.5], atol=1e-9)
    # not the earlier pose (the SDK's integer-division bug)
    assert p[1][0] > 9.99
    np.testing.assert_allclose(g.quat_to_euler(qi[0]), [0, 0, 0.25], atol=1e-9)
    ps, qs = g.interpolate_poses(times, pos, q, t0 + 500_000_000)
    assert ps.shape == (3,) and qs.shape == (4,)
    with pytest.raises(ValueError, match="outside"):
        g.interpolate_poses(times, pos, q, np.array([t0 - 1]))
    with pytest.raises(ValueError, match="strictly increasing"):
        g.interpolate_poses(times[::-1].copy(), pos, q, np.array([t0]))


def test_relative_pose_and_inverse() -> None:
    Ta = g.se3_from_xyzrpy([1, 2, 3, 0.1, 0.2, 0.3])
    Tb = g.se3_from_xyzrpy([-1, 0, 5, -0.3, 0.1, 1.3])
    Tab = g.relative_pose(Ta, Tb)
    np.testing.assert_allclose(Ta @ Tab, Tb, atol=1e-12)
    np.testing.assert_allclose(g.invert_se3(Ta) @ Ta, np.eye(4), atol=1e-12)
    pts = np.array([[1.0, 0, 0], [0, 2.0, 0]])
    np.testing.assert_allclose(g.transform_points(g.invert_se3(Ta), g.transform_points(Ta, pts)), pts,
                               atol=1e-12)


def test_errors_and_quat_mean() -> None:
    q1 = g.euler_to_quat([0, 0, 0.0])
    q2 = g.euler_to_quat([0, 0, np.radians(10.0)])
    assert g.rotation_error_deg(q1, q2) == pytest.approx(10.0, abs=1e-9)
    assert g.rotation_error_deg(q2, -q2) == pytest.approx(0.0, abs=1e-6)
    assert g.translation_error([0, 0, 0], [3, 4, 0]) == pytest.approx(5.0)
    m = g.quat_mean(np.stack([q1, -q2]))  # hemisphere alignment makes -q2 count as q2
    assert g.rotation_error_deg(m, g.euler_to_quat([0, 0, np.radians(5.0)])) < 1e-6
    with pytest.raises(ValueError, match="zero norm"):
        g.canonical_quat([0, 0, 0, 0.0])


def test_rotations_equal_scipys() -> None:
    """The conversions are the project's own (no scipy import at start-up); scipy is the reference."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    rpy = rng.uniform(-np.pi, np.pi, size=(500, 3)) * [1.0, 0.5, 1.0]
    ref = Rotation.from_euler("xyz", rpy)
    np.testing.assert_allclose(g.euler_to_quat(rpy), ref.as_quat(), rtol=0, atol=1e-15)
    np.testing.assert_allclose(g.se3_from_xyzrpy(np.c_[np.zeros((500, 3)), rpy])[:, :3, :3], ref.as_matrix(),
                               rtol=0, atol=1e-15)
    q = rng.normal(size=(500, 4))  # not unit: both normalise first
    np.testing.assert_allclose(g.pose_to_matrix(np.zeros((500, 3)), q)[:, :3, :3],
                               Rotation.from_quat(q).as_matrix(), rtol=0, atol=1e-15)
    np.testing.assert_allclose(g.quat_to_euler(q), Rotation.from_quat(q).as_euler("xyz"), atol=1e-12)
    mats = Rotation.from_quat(q).as_matrix()
    # Exact, nearly (KITTI's poses: about 1e-6) and barely orthogonal matrices, and half turns.
    half_turns = Rotation.from_rotvec(np.r_[np.eye(3), [[1.0, 1.0, 0.0]] / np.sqrt(2)] * np.pi).as_matrix()
    for R in (mats, mats + rng.normal(scale=1e-6, size=mats.shape),
              mats + rng.normal(scale=1e-13, size=mats.shape), half_turns):
        T = np.tile(np.eye(4), (len(R), 1, 1))
        T[:, :3, :3] = R
        ref_q = g.canonical_quat(Rotation.from_matrix(R).as_quat())
        np.testing.assert_allclose(g.matrix_to_pose(T)[1], ref_q, rtol=0, atol=1e-15)
        np.testing.assert_allclose(g.xyzrpy_from_se3(T)[:, 3:], Rotation.from_matrix(R).as_euler("xyz"),
                                   atol=1e-9)


def test_gimbal_lock_and_reflections() -> None:
    for pitch in (np.pi / 2, -np.pi / 2):
        T = g.se3_from_xyzrpy([1.0, 2.0, 3.0, 0.3, pitch, 0.7])
        xyzrpy = g.xyzrpy_from_se3(T)
        assert xyzrpy[5] == 0.0  # yaw set to 0, roll takes the whole turn about the one axis left
        np.testing.assert_allclose(g.se3_from_xyzrpy(xyzrpy), T, atol=1e-12)
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="non-positive determinant"):
        g.matrix_to_pose(np.stack([np.eye(4), mirror]))
