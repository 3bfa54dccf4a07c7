"""Navtech CTS350-X-like polar scans: 2D ray casting per azimuth, multiple returns, speckle and blur.

400 azimuths per scan (encoder 13 + 14k, angle from +x towards +y), 3768 bins of 0.0432 m (bin j at
(j + 0.5)·0.0432 m), each azimuth cast from the sensor pose at its own (irregular) timestamp. The
beam is treated as a vertical fan: every object whose footprint the horizontal ray crosses returns
power, scaled by how much of the beam it fills and by what the objects in front let through.
"""

from __future__ import annotations

import numpy as np

from tools.synth.raycast import _candidates, _intervals, _pairs
from tools.synth.rig import sensor_poses
from tools.synth.route import Trajectory
from tools.synth.town import Town

AZIMUTHS = 400
BINS = 3768
BIN_M = 0.0432
ENCODER_SIZE = 5600
MAX_RANGE_M = BINS * BIN_M
SCAN_PERIOD_US = 252_800
# Per kind (building, car, barrier, pole, trunk, crown): return strength and the share passed on.
_RCS = np.array([1.0, 0.55, 0.35, 0.6, 0.45, 0.3])
_PASS = np.array([0.12, 0.45, 0.6, 0.9, 0.8, 0.6])
# The near-range artefact of the real scans (mean of the first 50 bins, every 5th bin).
_NEAR = np.array([31.0, 33.0, 40.0, 47.0, 44.0, 44.0, 36.0, 23.0, 20.0, 21.0])


def encoder_values() -> np.ndarray:
    """Encoder ticks of the 400 rows: 13, 27, ..., 5599, as in the real scans."""
    step = ENCODER_SIZE // AZIMUTHS
    return (step - 1 + step * np.arange(AZIMUTHS)).astype(np.uint16)


def azimuth_times(start_us: int, rng: np.random.Generator) -> np.ndarray:
    """Irregular per-azimuth stamps like the real host stamping: bursts ~0.1 ms apart with occasional
    ~7.8 ms gaps, averaging ~630 µs, so one scan spans ~251.6 ms."""
    gaps = np.where(rng.random(AZIMUTHS - 1) < 0.06, rng.uniform(7000, 8400, AZIMUTHS - 1),
                    rng.uniform(8, 260, AZIMUTHS - 1))
    gaps *= rng.uniform(251_000, 252_200) / gaps.sum()
    return start_us + np.concatenate([[0], np.cumsum(np.maximum(1, np.round(gaps)))]).astype(np.int64)


def _entries_2d(town: Town, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, ...]:
    """Every (ray, object) crossing of the 2D rays with object footprints, nearest first per ray:
    ray index, entry distance, |cos| of incidence and object id (flat arrays)."""
    ref = np.array([*o.mean(axis=0), 0.0])
    margin = float(np.linalg.norm(o - ref[:2], axis=1).max(initial=0.0))
    boxes, cyls = _candidates(town, ref, MAX_RANGE_M + margin)
    ids, start, width = _intervals(town, ref, margin, boxes, cyls)
    ray, k = _pairs(np.arctan2(d[:, 1], d[:, 0]), ids, start, width)
    oid = ids[k]
    is_box = oid < town.n_boxes
    t = np.full(len(ray), np.inf)
    cos = np.zeros(len(ray))
    rb, ob = ray[is_box], oid[is_box]
    inv = 1.0 / np.where(np.abs(d[rb]) < 1e-12, 1e-12, d[rb])
    t1 = (town.box_lo[ob, :2] - o[rb]) * inv
    t2 = (town.box_hi[ob, :2] - o[rb]) * inv
    tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
    tn, tf = tmin.max(axis=1), tmax.min(axis=1)
    axis = tmin.argmax(axis=1)
    t[is_box] = np.where((tn <= tf) & (tn > 0), tn, np.inf)
    cos[is_box] = np.abs(d[rb, :][np.arange(len(rb)), axis])
    rc, oc = ray[~is_box], oid[~is_box] - town.n_boxes
    f = o[rc] - town.cyl_xy[oc]
    b = 2 * (f * d[rc]).sum(axis=1)
    r = town.cyl_radius[oc]
    disc = b * b - 4 * ((f ** 2).sum(axis=1) - r ** 2)
    tc = (-b - np.sqrt(np.maximum(disc, 0))) / 2
    t[~is_box] = np.where((disc >= 0) & (tc > 0), tc, np.inf)
    # At the entry point n·d = (f·d + t)/r = −√disc / (2r).
    cos[~is_box] = np.clip(np.sqrt(np.maximum(disc, 0)) / np.maximum(2 * r, 1e-9), 0, 1)
    hit = np.isfinite(t) & (t < MAX_RANGE_M)
    ray, t, cos, oid = ray[hit], t[hit], cos[hit], oid[hit]
    order = np.lexsort((t, ray))
    return ray[order], t[order], cos[order], oid[order]


def _correlated_exponential(rng: np.random.Generator, cell: int = 4) -> np.ndarray:
    """(400, 3768) float32 unit-mean noise, correlated over `cell` bins along range as the real range
    cells are wider than the 0.0432 m bins."""
    n = BINS // cell + 1
    coarse = rng.standard_exponential((AZIMUTHS, n), dtype=np.float32)
    w = np.tile(np.arange(cell, dtype=np.float32) / cell, n - 1)
    lo = np.repeat(coarse[:, :-1], cell, axis=1)
    hi = np.repeat(coarse[:, 1:], cell, axis=1)
    out = lo + (hi - lo) * w
    return out[:, :BINS]


def scan(town: Town, traj: Trajectory, stamps_us: np.ndarray, t0_us: int,
         rng: np.random.Generator) -> np.ndarray:
    """The (400, 3768) uint8 FFT power of one scan whose azimuths carry the given stamps."""
    t_s = (stamps_us - t0_us) / 1e6
    rot, pos = sensor_poses(traj, "radar", t_s)
    alpha = 2 * np.pi * encoder_values().astype(np.float64) / ENCODER_SIZE
    sub = np.array([-0.0039, 0.0039])                       # two rays across the 0.9° beam
    a = (alpha[:, None] + sub[None]).reshape(-1)
    rows = np.repeat(np.arange(AZIMUTHS), len(sub))
    d_s = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    d_w = np.einsum("nij,nj->ni", rot[rows], d_s)[:, :2]
    d_w /= np.linalg.norm(d_w, axis=1, keepdims=True)
    o = pos[rows, :2]
    ray, t, cos_inc, oid = _entries_2d(town, o, d_w)
    kind = town.kinds()[oid]
    fill = np.clip(town.heights()[oid] / 2.2, 0.25, 1.0)
    # What the objects in front of each return let through: a running product within each ray.
    log_pass = np.log(_PASS[kind])
    cum = np.cumsum(log_pass)
    first = np.searchsorted(ray, ray)             # index of each ray's nearest crossing
    before = np.exp(cum - log_pass - (cum[first] - log_pass[first]))
    amp = _RCS[kind] * fill * (0.25 + 0.75 * cos_inc) * before
    ok = amp > 1e-3
    r_idx = rows[ray[ok]]
    b_idx = np.floor(t[ok] / BIN_M).astype(np.int64)
    amp = amp[ok] / len(sub)
    # Each return spreads over range: a short Gaussian blur and a tail from the rough surface.
    offs = np.arange(-6, 40)
    kernel = np.exp(-0.5 * (offs / 1.6) ** 2) + 0.35 * np.where(offs > 0, np.exp(-offs / 9.0), 0.0)
    width = BINS + 64
    flat = (r_idx * width + 8 + b_idx)[:, None] + offs[None]
    power = np.bincount(flat.reshape(-1), weights=(amp[:, None] * kernel[None]).reshape(-1),
                        minlength=AZIMUTHS * width).reshape(AZIMUTHS, width)[:, 8:8 + BINS].astype(np.float32)
    # A little ground clutter near the car.
    n_clutter = int(rng.binomial(AZIMUTHS * BINS, 0.0015))
    cr, cb = rng.integers(0, AZIMUTHS, n_clutter), rng.integers(0, BINS, n_clutter)
    power[cr, cb] += rng.uniform(0, 0.25, n_clutter) * np.exp(-cb * BIN_M / 40.0)
    blur = 0.5 * power
    blur[1:] += 0.25 * power[:-1]
    blur[0] += 0.25 * power[-1]
    blur[:-1] += 0.25 * power[1:]
    blur[-1] += 0.25 * power[0]
    rng_m = ((np.arange(BINS) + 0.5) * BIN_M).astype(np.float32)
    gain = (60.0 * (25.0 / np.maximum(rng_m, 12.0)) ** 0.8).astype(np.float32)
    x = _correlated_exponential(rng)                # speckle
    x *= 0.6
    x += 0.4
    x *= blur
    x *= gain
    value = np.log1p(x)
    value *= np.float32(48.0 / np.log(10.0))        # 48 · log10(1 + power · gain · speckle)
    floor = _correlated_exponential(rng)
    floor *= (9.0 * (1.15 - 0.35 * rng_m / MAX_RANGE_M)).astype(np.float32)
    value += floor
    near = np.interp(np.arange(50), np.arange(0, 50, 5), _NEAR)
    value[:, :50] = np.maximum(value[:, :50], near + rng.normal(0, 3, (AZIMUTHS, 50)))
    np.round(value, out=value)
    return np.clip(value, 0, 136).astype(np.uint8)
