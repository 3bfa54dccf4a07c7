"""Routes through the street grid and the vehicle's motion along them.

A route is a closed loop of intersections; the car keeps to the left lane (UK traffic), rounds
corners on arcs, slows for them and accelerates out. `Trajectory.pose` gives the vehicle (stereo
camera) frame's pose at any time: x north, y east, z down, Oxford roll/pitch/yaw.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from tools.synth.town import LANE_OFFSET_M, Town

VEHICLE_HEIGHT_M = 1.65   # stereo camera (vehicle frame origin) above the ground
CORNER_RADIUS_M = 7.0

# Routes as corner lists of (street_x index, street_y index) on a 3 × 3 block grid.
ROUTES: dict[str, list[tuple[int, int]]] = {
    "outer": [(0, 0), (0, 3), (3, 3), (3, 0)],
    "inner": [(1, 0), (1, 3), (2, 3), (2, 0)],
    "meander": [(0, 0), (3, 0), (3, 1), (0, 1), (0, 2), (3, 2), (3, 3), (0, 3)],
}
ROUTE_NAMES = tuple(name for base in ROUTES for name in (base, base + "-reverse"))


def route_corners(town: Town, route: str) -> np.ndarray:
    """(K, 2) corner positions of a named route (`outer`, `inner`, `meander`, each `-reverse`)."""
    base = route.removesuffix("-reverse")
    if base not in ROUTES:
        raise ValueError(f"unknown route {route!r} (known: {', '.join(ROUTE_NAMES)})")
    pts = np.array([(town.street_x[i], town.street_y[j]) for i, j in ROUTES[base]], dtype=np.float64)
    return pts[::-1].copy() if route.endswith("-reverse") else pts


def lane_path(corners: np.ndarray, lane_offset: float = LANE_OFFSET_M, radius: float = CORNER_RADIUS_M,
              step: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """One lap of the closed loop offset into the left lane with arc corners: (M, 2) points every
    ~`step` metres and their signed curvature (M,) (positive = turning left)."""
    k = len(corners)
    seg_dir = np.roll(corners, -1, axis=0) - corners
    seg_dir /= np.linalg.norm(seg_dir, axis=1, keepdims=True)
    left = np.stack([seg_dir[:, 1], -seg_dir[:, 0]], axis=1)
    pieces: list[np.ndarray] = []
    curv: list[np.ndarray] = []
    entries, exits, arcs = [], [], []
    for c in range(k):
        u1, u2 = seg_dir[c - 1], seg_dir[c]
        p1 = corners[c] + left[c - 1] * lane_offset
        p2 = corners[c] + left[c] * lane_offset
        cross = u1[0] * u2[1] - u1[1] * u2[0]
        dot = float(np.clip(u1 @ u2, -1, 1))
        if abs(cross) < 1e-9:
            entries.append(p2)
            exits.append(p2)
            arcs.append(None)
            continue
        s = np.linalg.solve(np.stack([u1, -u2], 1), p2 - p1)
        corner = p1 + s[0] * u1
        turn = np.arctan2(cross, dot)   # > 0 turns towards +y of +x, i.e. right in NED seen from above
        tan_len = radius * np.tan(abs(turn) / 2)
        a, b = corner - u1 * tan_len, corner + u2 * tan_len
        side = np.array([-u1[1], u1[0]]) * np.sign(turn)
        centre = a + side * radius
        entries.append(a)
        exits.append(b)
        arcs.append((centre, a, turn))
    for c in range(k):
        start, end = exits[c], entries[(c + 1) % k]
        n = max(2, int(np.ceil(np.linalg.norm(end - start) / step)))
        pieces.append(start + (end - start) * (np.arange(n) / n)[:, None])
        curv.append(np.zeros(n))
        arc = arcs[(c + 1) % k]
        if arc is not None:
            centre, a, turn = arc
            m = max(2, int(np.ceil(abs(turn) * radius / step)))
            ang0 = np.arctan2(a[1] - centre[1], a[0] - centre[0])
            ang = ang0 + turn * np.arange(m) / m
            pieces.append(centre + radius * np.stack([np.cos(ang), np.sin(ang)], 1))
            # Curvature sign: left turns (towards −y when heading +x) are positive.
            curv.append(np.full(m, -np.sign(turn) / radius))
    return np.concatenate(pieces), np.concatenate(curv)


@dataclass(frozen=True)
class Trajectory:
    """The vehicle's motion: arc length s(t) along a looped path, sampled every `dt` seconds."""

    path_xy: np.ndarray       # (M, 2) one lap
    path_s: np.ndarray        # (M,) arc length at each point
    lap_length: float
    heading: np.ndarray       # (M,) unwrapped tangent heading (yaw) at each point
    curvature: np.ndarray     # (M,)
    times: np.ndarray         # (T,) seconds
    s_of_t: np.ndarray        # (T,) arc length travelled (from the lap start)
    v_of_t: np.ndarray        # (T,) speed m/s
    bump_phase: np.ndarray    # (3,) phases of the suspension oscillations

    def _lookup(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        s = np.interp(t, self.times, self.s_of_t)
        v = np.interp(t, self.times, self.v_of_t)
        acc = np.interp(t, self.times, np.gradient(self.v_of_t, self.times))
        sl = np.mod(s, self.lap_length)
        x = np.interp(sl, self.path_s, self.path_xy[:, 0], period=self.lap_length)
        y = np.interp(sl, self.path_s, self.path_xy[:, 1], period=self.lap_length)
        hc, hs = np.cos(self.heading), np.sin(self.heading)
        yaw = np.arctan2(np.interp(sl, self.path_s, hs, period=self.lap_length),
                         np.interp(sl, self.path_s, hc, period=self.lap_length))
        kappa = np.interp(sl, self.path_s, self.curvature, period=self.lap_length)
        return x, y, yaw, v, acc, kappa

    def pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vehicle pose at times t (s): rotations (N, 3, 3) and positions (N, 3) in the town frame."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        x, y, yaw, v, acc, kappa = self._lookup(t)
        ph = self.bump_phase
        pitch = 0.008 * acc + 0.002 * np.sin(2 * np.pi * 1.1 * t + ph[0])
        roll = 0.01 * v * v * kappa + 0.0015 * np.sin(2 * np.pi * 0.8 * t + ph[1])
        z = -VEHICLE_HEIGHT_M + 0.01 * np.sin(2 * np.pi * 1.4 * t + ph[2])
        rot = Rotation.from_euler("xyz", np.stack([roll, pitch, yaw], 1)).as_matrix()
        return rot, np.stack([x, y, z], 1)

    def speed(self, t: np.ndarray) -> np.ndarray:
        """Speed (m/s) at times t."""
        return np.interp(np.asarray(t, dtype=np.float64), self.times, self.v_of_t)


def make_trajectory(town: Town, route: str, duration_s: float, start_m: float = 0.0,
                    cruise_mps: float = 8.5, lane_offset: float = LANE_OFFSET_M, seed: int = 0,
                    dt: float = 0.01) -> Trajectory:
    """Drive `route` for `duration_s` from `start_m` metres into the lap at a corner-limited speed."""
    path, kappa = lane_path(route_corners(town, route), lane_offset)
    seg = np.linalg.norm(np.diff(np.vstack([path, path[:1]]), axis=0), axis=1)
    path_s = np.concatenate([[0.0], np.cumsum(seg)[:-1]])
    lap = float(seg.sum())
    tangent = np.roll(path, -1, axis=0) - np.roll(path, 1, axis=0)
    heading = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    # Speed limit along two laps beyond the start, then acceleration-limited passes both ways.
    laps = int(np.ceil((start_m + cruise_mps * 1.2 * duration_s) / lap)) + 2
    s_all = np.concatenate([path_s + i * lap for i in range(laps)])
    k_all = np.tile(np.abs(kappa), laps)
    # Curvature is seen a little ahead so the car brakes before the arc, not in it.
    k_all = np.maximum(k_all, np.concatenate([k_all[25:], np.zeros(25)]))
    v = np.minimum(cruise_mps, np.sqrt(2.2 / np.maximum(k_all, 1e-6)))
    ds = np.diff(s_all, prepend=s_all[0])
    for i in range(1, len(v)):
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * 1.2 * ds[i]))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * 1.8 * ds[i + 1]))
    rng = np.random.default_rng(seed)
    n = int(np.ceil(duration_s / dt)) + 2
    times = np.arange(n) * dt
    s_t = np.empty(n)
    v_t = np.empty(n)
    s_t[0] = start_m
    wobble = 1 + 0.04 * np.sin(2 * np.pi * times / rng.uniform(15, 25) + rng.uniform(0, 6.3))
    for i in range(n):
        v_t[i] = np.interp(s_t[i], s_all, v) * wobble[i]
        if i + 1 < n:
            s_t[i + 1] = s_t[i] + v_t[i] * dt
    return Trajectory(path, path_s, lap, heading, kappa, times, s_t, v_t, rng.uniform(0, 2 * np.pi, 3))
