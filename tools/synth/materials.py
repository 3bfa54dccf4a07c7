"""What surfaces look like: camera albedo (with windows, lane markings, paving) and LiDAR reflectivity."""

from __future__ import annotations

import numpy as np

from tools.synth.raycast import GROUND, MISS
from tools.synth.town import (
    BARRIER,
    BUILDING,
    CAR,
    ROAD_HALF_WIDTH_M,
    SIDEWALK_EDGE_M,
    Town,
)

_ASPHALT = np.array([0.24, 0.24, 0.26])
_MARKING = np.array([0.92, 0.92, 0.88])
_PAVING = np.array([0.58, 0.57, 0.53])
_GRASS = np.array([0.27, 0.42, 0.2])
_GLASS = np.array([0.16, 0.21, 0.29])
_ROOF = np.array([0.32, 0.3, 0.3])
# LiDAR reflectivity of each object kind (building, car, barrier, pole, trunk, crown).
_KIND_REFLECT = np.array([0.45, 0.5, 0.95, 0.6, 0.3, 0.22])


def _hash_noise(x: np.ndarray, y: np.ndarray, scale: float) -> np.ndarray:
    """Cheap deterministic value noise in [−1, 1] on a grid of cell size `scale`."""
    ix, iy = np.floor(x / scale).astype(np.int64), np.floor(y / scale).astype(np.int64)
    h = (ix * 73856093) ^ (iy * 19349663)
    return ((h % 1024) / 511.5 - 1.0).astype(np.float64)


def _street_offsets(town: Town, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance of each point to the nearest east-west (constant x) and north-south street centre line."""
    dx = np.abs(p[:, 0:1] - town.street_x[None]).min(axis=1)
    dy = np.abs(p[:, 1:2] - town.street_y[None]).min(axis=1)
    return dx, dy


def _ground_kind(town: Town, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Masks of road, lane marking and sidewalk for ground points."""
    dx, dy = _street_offsets(town, p)
    road = (dx < ROAD_HALF_WIDTH_M) | (dy < ROAD_HALF_WIDTH_M)
    crossing = (dx < SIDEWALK_EDGE_M) & (dy < SIDEWALK_EDGE_M)
    dash_x = (dx < 0.09) & (np.mod(p[:, 1], 6.0) < 3.0)
    dash_y = (dy < 0.09) & (np.mod(p[:, 0], 6.0) < 3.0)
    edge = (np.abs(dx - ROAD_HALF_WIDTH_M + 0.3) < 0.07) | (np.abs(dy - ROAD_HALF_WIDTH_M + 0.3) < 0.07)
    marking = road & ~crossing & (dash_x | dash_y | edge)
    sidewalk = ~road & ((dx < SIDEWALK_EDGE_M) | (dy < SIDEWALK_EDGE_M))
    return road, marking, sidewalk


def _window(town: Town, obj: np.ndarray, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Whether each building hit falls on a window of its facade."""
    along = np.where(np.abs(n[:, 0]) > 0.5, p[:, 1], p[:, 0]) + obj * 1.37
    h = -p[:, 2]
    top = -town.box_lo[obj, 2]
    upper = (np.mod(along, 3.2) > 0.8) & (np.mod(along, 3.2) < 2.3) & (np.mod(h, 3.3) > 1.0) & \
        (np.mod(h, 3.3) < 2.4) & (h > 3.3) & (h < top - 0.6)
    shop = (h > 0.4) & (h < 2.6) & (np.mod(along + obj * 0.7, 5.5) < 3.6) & (obj % 3 == 0)
    return (upper | shop) & (np.abs(n[:, 2]) < 0.5)


def albedo(town: Town, obj: np.ndarray, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(N, 3) surface colour at the hits (MISS rows are left black)."""
    out = np.zeros((len(obj), 3))
    g = obj == GROUND
    if g.any():
        pg = p[g]
        road, marking, sidewalk = _ground_kind(town, pg)
        col = np.where(road[:, None], _ASPHALT, np.where(sidewalk[:, None], _PAVING, _GRASS))
        grain = 0.06 * _hash_noise(pg[:, 0], pg[:, 1], 0.5) + 0.04 * _hash_noise(pg[:, 0], pg[:, 1], 3.0)
        paving = sidewalk & ((np.mod(pg[:, 0], 0.9) < 0.05) | (np.mod(pg[:, 1], 0.9) < 0.05))
        col = col * (1 + grain[:, None]) * np.where(paving, 0.8, 1.0)[:, None]
        out[g] = np.where(marking[:, None], _MARKING, col)
    o = obj >= 0
    if o.any():
        ids = obj[o]
        kinds = town.kinds()[ids]
        col = town.colours()[ids].copy()
        po, no = p[o], n[o]
        b = kinds == BUILDING
        if b.any():
            win = _window(town, ids[b], po[b], no[b])
            roof = no[b, 2] < -0.5
            cb = np.where(win[:, None], _GLASS, col[b])
            col[b] = np.where(roof[:, None], _ROOF, cb)
        c = kinds == CAR
        if c.any():
            top = -town.box_lo[ids[c], 2]
            glass = (-po[c, 2] > 0.62 * top) & (no[c, 2] > -0.5)
            col[c] = np.where(glass[:, None], _GLASS * 0.7, col[c])
        r = kinds == BARRIER
        if r.any():
            stripe = np.mod(-po[r, 2] * 4.0, 1.0) < 0.5
            col[r] = np.where(stripe[:, None], 0.95, col[r])
        out[o] = col * (1 + 0.04 * _hash_noise(po[:, 0] + po[:, 2], po[:, 1] - po[:, 2], 0.7))[:, None]
    out[obj == MISS] = 0.0
    return np.clip(out, 0.0, 1.0)


def reflectivity(town: Town, obj: np.ndarray, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(N,) LiDAR reflectivity 0..1 at the hits: markings and barriers bright, glass and asphalt dark."""
    out = np.zeros(len(obj))
    g = obj == GROUND
    if g.any():
        road, marking, sidewalk = _ground_kind(town, p[g])
        out[g] = np.where(marking, 0.75, np.where(road, 0.12, np.where(sidewalk, 0.28, 0.2)))
    o = obj >= 0
    if o.any():
        ids = obj[o]
        kinds = town.kinds()[ids]
        refl = _KIND_REFLECT[kinds] * (0.7 + 0.6 * town.colours()[ids].mean(axis=1))
        b = kinds == BUILDING
        if b.any():
            win = _window(town, ids[b], p[o][b], n[o][b])
            refl[b] = np.where(win, 0.08, refl[b])
        out[o] = refl
    return np.clip(out, 0.0, 1.0)
