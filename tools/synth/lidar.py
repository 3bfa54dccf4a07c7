"""HDL-32E-like LiDAR sweeps by ray casting, in the SDK's raw conventions (FORMATS §1.4).

A sweep has N firings (columns); firing c happens at its own time and azimuth, from the sensor pose
at that time (no motion compensation, like the real scans). The ray of laser k at azimuth θ leaves
the sensor frame's (0, 0, −0.090805) along (sin θ cos e_k, −cos θ cos e_k, sin e_k), z down.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tools.synth.materials import reflectivity
from tools.synth.raycast import cast
from tools.synth.rig import sensor_poses
from tools.synth.route import Trajectory
from tools.synth.town import Town

ELEVATIONS_RAD = np.array([
    -0.1862, -0.1628, -0.1396, -0.1164, -0.0930, -0.0698, -0.0466, -0.0232, 0.0, 0.0232, 0.0466, 0.0698,
    0.0930, 0.1164, 0.1396, 0.1628, 0.1862, 0.2094, 0.2327, 0.2560, 0.2793, 0.3025, 0.3259, 0.3491,
    0.3723, 0.3957, 0.4189, 0.4421, 0.4655, 0.4887, 0.5119, 0.5353,
])
BASE_TO_FIRE_HEIGHT_M = 0.090805
MIN_RANGE_M = 1.0
MAX_RANGE_M = 100.0
SWEEP_PERIOD_S = 0.05


@dataclass(frozen=True)
class LidarNoise:
    """Range noise (m, Gaussian σ), the share of dropped returns and intensity noise (σ, counts)."""

    range_sigma_m: float = 0.015
    dropout: float = 0.015
    intensity_sigma: float = 3.0


NO_NOISE = LidarNoise(0.0, 0.0, 0.0)


def firing_directions(azimuth_rad: np.ndarray) -> np.ndarray:
    """(32, N, 3) unit ray directions in the sensor frame for each laser and firing azimuth."""
    e = ELEVATIONS_RAD[:, None]
    th = np.asarray(azimuth_rad, dtype=np.float64)[None, :]
    return np.stack(np.broadcast_arrays(np.sin(th) * np.cos(e), -np.cos(th) * np.cos(e), np.sin(e)), -1)


def sweep(town: Town, traj: Trajectory, sensor: str, times_s: np.ndarray, azimuth_rad: np.ndarray,
          rng: np.random.Generator, noise: LidarNoise = LidarNoise()) -> tuple[np.ndarray, np.ndarray]:
    """Ray cast one sweep: ranges (32, N) in metres (0 = no return) and intensities (32, N) uint8."""
    n = len(times_s)
    # The pose changes smoothly within 50 ms: compute it at a few knots and interpolate.
    knots = np.linspace(times_s[0], times_s[-1], 9)
    rot_k, pos_k = sensor_poses(traj, sensor, knots)
    pos = np.stack([np.interp(times_s, knots, pos_k[:, i]) for i in range(3)], axis=1)
    rot = _interp_rotations(knots, rot_k, times_s)
    d_s = firing_directions(azimuth_rad)                        # (32, N, 3)
    d_w = np.einsum("nij,knj->kni", rot, d_s).reshape(-1, 3)
    o_w = (pos + rot @ np.array([0.0, 0.0, -BASE_TO_FIRE_HEIGHT_M])).reshape(1, n, 3)
    o_w = np.broadcast_to(o_w, (32, n, 3)).reshape(-1, 3)
    hits = cast(town, o_w, d_w, MAX_RANGE_M, ref=pos[n // 2])
    r = hits.t.copy()
    ok = np.isfinite(r)
    p = o_w + np.where(ok, r, 0.0)[:, None] * d_w
    refl = reflectivity(town, hits.obj, p, hits.normal)
    cos_inc = np.abs((hits.normal * d_w).sum(axis=1))
    inten = 255.0 * refl * (0.35 + 0.65 * cos_inc) * np.exp(-np.where(ok, r, 0) / 250.0)
    if noise.range_sigma_m > 0:
        r = r + rng.normal(0.0, noise.range_sigma_m, r.shape)
    if noise.intensity_sigma > 0:
        inten = inten + rng.normal(0.0, noise.intensity_sigma, inten.shape)
    if noise.dropout > 0:
        ok &= rng.random(r.shape) >= noise.dropout
    ok &= (r > MIN_RANGE_M) & (r < MAX_RANGE_M)
    ranges = np.where(ok, r, 0.0).reshape(32, n)
    inten = np.where(ok, np.clip(np.round(inten), 1, 255), 0).astype(np.uint8).reshape(32, n)
    return ranges, inten


def to_points(ranges: np.ndarray, intensity: np.ndarray, azimuth_rad: np.ndarray) -> np.ndarray:
    """(4, M) x, y, z, intensity in the sensor frame as the SDK decodes a raw scan (ring-major)."""
    d = firing_directions(azimuth_rad)
    xyz = ranges[..., None] * d
    xyz[..., 2] -= BASE_TO_FIRE_HEIGHT_M
    keep = ranges > MIN_RANGE_M
    return np.vstack([xyz[keep].T, intensity[keep].astype(np.float64)[None]]).astype(np.float32)


def _interp_rotations(knots: np.ndarray, rots: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rotations at times t, linearly blended between knot rotations and re-orthonormalised."""
    idx = np.clip(np.searchsorted(knots, t, side="right") - 1, 0, len(knots) - 2)
    w = ((t - knots[idx]) / (knots[idx + 1] - knots[idx]))[:, None, None]
    m = rots[idx] * (1 - w) + rots[idx + 1] * w
    u, _, vt = np.linalg.svd(m)
    return u @ vt
