"""Error statistics against hand-computed values: yaw wrap at 180°, quaternion sign flip, p95, RMSE, MAE."""

from __future__ import annotations

import math

import numpy as np
import pytest

from unloc_core.metrics import (
    error_stats,
    euler_zyx_deg,
    interpolate_poses,
    pose_errors,
    rotation_error_deg,
    wrap_deg,
)


def quat(yaw_deg: float = 0.0, roll_deg: float = 0.0, pitch_deg: float = 0.0) -> np.ndarray:
    """(x, y, z, w) of R = Rz(yaw)·Ry(pitch)·Rx(roll), composed by hand."""
    cy, sy = math.cos(math.radians(yaw_deg) / 2), math.sin(math.radians(yaw_deg) / 2)
    cp, sp = math.cos(math.radians(pitch_deg) / 2), math.sin(math.radians(pitch_deg) / 2)
    cr, sr = math.cos(math.radians(roll_deg) / 2), math.sin(math.radians(roll_deg) / 2)
    return np.array(
        [
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        ]
    )


def trajectory() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    t_true = np.array([[0, 0, 0], [10, 0, 0], [0, 0, 0], [0, 0, 0]], dtype=float)
    t_est = np.array([[3, 4, 0], [10, 0, 1], [0, 0, 0], [0, 0, 0]], dtype=float)
    q_true = np.stack([quat(), quat(179.0), quat(30.0), quat()])
    q_est = np.stack([quat(), quat(-179.0), -quat(30.0), quat(roll_deg=10.0)])
    return t_true, q_true, t_est, q_est


def test_per_sample_errors_handle_wrap_and_sign_flip() -> None:
    t_true, q_true, t_est, q_est = trajectory()
    err = pose_errors(t_true, q_true, t_est, q_est, np.array([10, 20, 30, 40]))
    np.testing.assert_allclose(err.translation_m, [5.0, 1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(err.rotation_deg, [0.0, 2.0, 0.0, 10.0], atol=1e-6)
    expected_axis = np.array(
        [
            [3, 4, 0, 0, 0, 0],
            [0, 0, 1, 2, 0, 0],
            [0, 0, 0, 0, 0, 0],
            [0, 0, 0, 0, 10, 0],
        ],
        dtype=float,
    )
    np.testing.assert_allclose(err.axis, expected_axis, atol=1e-6)
    assert err.timestamps_ns.tolist() == [10, 20, 30, 40]


def test_statistics_match_hand_computed_values() -> None:
    stats = error_stats(pose_errors(*trajectory()))
    assert stats.count == 4
    t, r = stats.translation_m, stats.rotation_deg
    assert t.mean == pytest.approx(1.5)
    assert t.median == pytest.approx(0.5)
    assert t.p95 == pytest.approx(4.4)  # sorted [0, 0, 1, 5], rank 0.95*3 = 2.85
    assert t.rmse == pytest.approx(math.sqrt(6.5))
    assert t.max == pytest.approx(5.0)
    assert r.mean == pytest.approx(3.0, abs=1e-6)
    assert r.median == pytest.approx(1.0, abs=1e-6)
    assert r.p95 == pytest.approx(8.8, abs=1e-6)
    expected_rmse = {"x": 1.5, "y": 2.0, "z": 0.5, "yaw": 1.0, "roll": 5.0, "pitch": 0.0}
    expected_mae = {"x": 0.75, "y": 1.0, "z": 0.25, "yaw": 0.5, "roll": 2.5, "pitch": 0.0}
    for axis, value in expected_rmse.items():
        assert stats.rmse_axis[axis] == pytest.approx(value, abs=1e-6), axis
    for axis, value in expected_mae.items():
        assert stats.mae_axis[axis] == pytest.approx(value, abs=1e-6), axis
    assert stats.rmse_translation == pytest.approx(4.0 / 3.0)
    assert stats.rmse_rotation == pytest.approx(2.0, abs=1e-6)
    assert stats.mae_rotation == pytest.approx(1.0, abs=1e-6)
    d = stats.to_dict()
    assert d["count"] == 4 and d["translation_m"]["p95"] == pytest.approx(4.4)


def test_angle_helpers() -> None:
    np.testing.assert_allclose(wrap_deg(np.array([180.0, -180.0, 359.0, -358.0])), [-180, -180, -1, 2])
    e = euler_zyx_deg(np.stack([quat(120.0, 5.0, -7.0)]))
    np.testing.assert_allclose(e[0], [120.0, 5.0, -7.0], atol=1e-9)
    assert rotation_error_deg(quat(0.0)[None], -quat(0.0)[None])[0] == pytest.approx(0.0, abs=1e-6)


def test_interpolation_slerps_across_the_wrap() -> None:
    pos, q, inside = interpolate_poses(
        np.array([0, 10, 20]),
        np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0]], dtype=float),
        np.stack([quat(0.0), quat(90.0), quat(-170.0)]),
        np.array([5, 15, 25, -1]),
    )
    np.testing.assert_allclose(pos[:2], [[5, 0, 0], [10, 5, 0]])
    yaw = euler_zyx_deg(q)[:, 0]
    assert yaw[0] == pytest.approx(45.0)
    assert wrap_deg(yaw[1] - 140.0) == pytest.approx(0.0, abs=1e-9)  # 90 → 190 (= -170) the short way
    assert inside.tolist() == [True, True, False, False]


def test_bad_input_is_rejected() -> None:
    t_true, q_true, t_est, q_est = trajectory()
    with pytest.raises(ValueError, match="differ in length"):
        pose_errors(t_true, q_true, t_est[:2], q_est[:2])
    q_bad = q_est.copy()
    q_bad[2] = 0.0
    with pytest.raises(ValueError, match="row 2"):
        pose_errors(t_true, q_true, t_est, q_bad)
    with pytest.raises(ValueError, match="no samples"):
        error_stats(pose_errors(t_true[:0], q_true[:0], t_est[:0], q_est[:0]))
