"""Vectorised ray casting against the town: ground plane, axis-aligned boxes and vertical cylinders.

Rays that share (nearly) one origin are culled by azimuth: each object covers an interval of
horizontal angles seen from the reference origin, and only the rays inside it are tested. Ray
origins may move a little (motion during a LiDAR sweep); `margin` widens the objects to match.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tools.synth.town import Town

GROUND = -1
MISS = -2
_CHUNK = 1 << 16


@dataclass(frozen=True)
class Hits:
    """First hit of each ray: distance along the unit direction (inf if none), object id
    (boxes, then cylinders; GROUND, MISS) and the surface normal (unit, facing the ray)."""

    t: np.ndarray
    obj: np.ndarray
    normal: np.ndarray


def cast(town: Town, origins: np.ndarray, dirs: np.ndarray, max_range: float,
         ref: np.ndarray | None = None, margin: float = 0.0) -> Hits:
    """Cast (N, 3) rays with unit directions; hits beyond `max_range` count as misses."""
    origins = np.broadcast_to(np.asarray(origins, dtype=np.float64), np.shape(dirs))
    dirs = np.asarray(dirs, dtype=np.float64)
    ref = origins.mean(axis=0) if ref is None else np.asarray(ref, dtype=np.float64)
    margin = max(margin, float(np.linalg.norm(origins - ref, axis=1).max(initial=0.0)))
    n = dirs.shape[0]
    t = np.full(n, np.inf)
    obj = np.full(n, MISS, dtype=np.int64)
    normal = np.zeros((n, 3))
    # Rays that descend meet the ground within a horizontal reach; only nearer objects can be hit.
    # Rays that climb can only hit objects taller than their origin.
    hz = np.linalg.norm(dirs[:, :2], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        reach = np.where(dirs[:, 2] > 1e-9, -origins[:, 2] / dirs[:, 2] * hz, np.inf)
    bounds = (6.0, 15.0, 35.0, max_range)
    cls = np.searchsorted(np.array(bounds[:-1]), np.minimum(reach, max_range))
    cls[~np.isfinite(reach)] = len(bounds)
    min_height = float(-origins[:, 2].max(initial=0.0)) - margin
    for c in range(len(bounds) + 1):
        rays = np.nonzero(cls == c)[0]
        if not len(rays):
            continue
        bound = bounds[c] if c < len(bounds) else max_range
        boxes, cyls = _candidates(town, ref, bound + margin, min_height if c == len(bounds) else None)
        for s in range(0, len(rays), _CHUNK):
            sub = rays[s:s + _CHUNK]
            ts, ob, nm = t[sub], obj[sub], normal[sub]
            _cast_chunk(town, origins[sub], dirs[sub], ref, margin, boxes, cyls, ts, ob, nm)
            t[sub], obj[sub], normal[sub] = ts, ob, nm
    # The ground plane z = 0 (z down, so rays with d_z > 0 descend towards it).
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = np.where(dirs[:, 2] > 1e-9, -origins[:, 2] / dirs[:, 2], np.inf)
    g = (tg > 0) & (tg < t)
    t[g], obj[g] = tg[g], GROUND
    normal[g] = (0.0, 0.0, -1.0)
    far = t > max_range
    t[far], obj[far] = np.inf, MISS
    normal[far] = 0.0
    return Hits(t, obj, normal)


def _candidates(town: Town, ref: np.ndarray, reach: float,
                min_height: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the boxes and cylinders whose footprint comes within `reach` of the origin (and,
    if given, whose top is above `min_height` metres)."""
    nearest = np.clip(ref[:2], town.box_lo[:, :2], town.box_hi[:, :2])
    keep_b = np.linalg.norm(nearest - ref[:2], axis=1) <= reach
    dc = np.linalg.norm(town.cyl_xy - ref[:2], axis=1) - town.cyl_radius
    keep_c = dc <= reach
    if min_height is not None:
        keep_b &= -town.box_lo[:, 2] > min_height
        keep_c &= -town.cyl_z[:, 0] > min_height
    return np.nonzero(keep_b)[0], np.nonzero(keep_c)[0]


def _intervals(town: Town, ref: np.ndarray, margin: float, boxes: np.ndarray,
               cyls: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Azimuth interval (start in [−π, π), width) that each candidate covers; width 2π if the
    origin is inside its widened footprint. Returns (object ids, start, width)."""
    lo = town.box_lo[boxes, :2] - margin - ref[:2]
    hi = town.box_hi[boxes, :2] + margin - ref[:2]
    corners = np.stack([lo, np.stack([lo[:, 0], hi[:, 1]], 1), hi, np.stack([hi[:, 0], lo[:, 1]], 1)], 1)
    ang = np.arctan2(corners[..., 1], corners[..., 0])
    centre = np.arctan2((lo[:, 1] + hi[:, 1]) / 2, (lo[:, 0] + hi[:, 0]) / 2)
    rel = np.mod(ang - centre[:, None] + np.pi, 2 * np.pi) - np.pi
    b_start, b_width = centre + rel.min(1), rel.max(1) - rel.min(1)
    inside = (lo[:, 0] <= 0) & (hi[:, 0] >= 0) & (lo[:, 1] <= 0) & (hi[:, 1] >= 0)
    b_width[inside] = 2 * np.pi
    rel_c = town.cyl_xy[cyls] - ref[:2]
    dist = np.linalg.norm(rel_c, axis=1)
    rad = town.cyl_radius[cyls] + margin
    half = np.arcsin(np.clip(rad / np.maximum(dist, 1e-9), 0, 1))
    c_start = np.arctan2(rel_c[:, 1], rel_c[:, 0]) - half
    c_width = np.where(dist <= rad, 2 * np.pi, 2 * half)
    ids = np.concatenate([boxes, town.n_boxes + cyls])
    start = np.mod(np.concatenate([b_start, c_start]) + np.pi, 2 * np.pi) - np.pi
    return ids, start, np.concatenate([b_width, c_width]) + 1e-9


def _pairs(phi: np.ndarray, ids: np.ndarray, start: np.ndarray,
           width: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All (ray, k) pairs whose ray azimuth lies in the interval of object ids[k]."""
    order = np.argsort(phi, kind="stable")
    sphi = phi[order]
    n = len(phi)
    full = width >= 2 * np.pi
    end = start + width
    a = np.searchsorted(sphi, start)
    b = np.searchsorted(sphi, np.minimum(end, np.pi), side="right")
    wrap = ~full & (end > np.pi)
    wb = np.searchsorted(sphi, end[wrap] - 2 * np.pi, side="right")
    a = np.where(full, 0, a)
    b = np.where(full, n, b)
    lo = np.concatenate([a, np.zeros(int(wrap.sum()), dtype=np.int64)])
    hi = np.concatenate([b, wb])
    oid = np.concatenate([np.arange(len(ids)), np.nonzero(wrap)[0]])
    counts = np.maximum(hi - lo, 0)
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    offsets = np.repeat(np.cumsum(counts) - counts, counts)
    idx = np.arange(total) - offsets + np.repeat(lo, counts)
    return order[idx], np.repeat(oid, counts)


def _cast_chunk(town: Town, o: np.ndarray, d: np.ndarray, ref: np.ndarray, margin: float,
                boxes: np.ndarray, cyls: np.ndarray, t: np.ndarray, obj: np.ndarray,
                normal: np.ndarray) -> None:
    """Nearest object hit for one chunk of rays, written into t, obj and normal in place."""
    ids, start, width = _intervals(town, ref, margin, boxes, cyls)
    phi = np.arctan2(d[:, 1], d[:, 0])
    ray, k = _pairs(phi, ids, start, width)
    if not len(ray):
        return
    # Height culling: at the object's nearest horizontal distance a climbing ray must still be below
    # the object's top, and a descending ray must not have reached the ground yet.
    lo = np.concatenate([town.box_lo[boxes, :2], town.cyl_xy[cyls] - town.cyl_radius[cyls, None]])
    hi = np.concatenate([town.box_hi[boxes, :2], town.cyl_xy[cyls] + town.cyl_radius[cyls, None]])
    rho = np.maximum(np.linalg.norm(np.clip(ref[:2], lo, hi) - ref[:2], axis=1) - margin, 0.0)
    top = town.heights()[ids] + margin
    hz = np.maximum(np.linalg.norm(d[:, :2], axis=1), 1e-12)
    climb = -d[:, 2] / hz
    height = -o[:, 2]
    ray_height_at = height[ray] + rho[k] * climb[ray]
    keep = np.where(climb[ray] >= 0, ray_height_at <= top[k], ray_height_at >= -margin * (1 - climb[ray]))
    ray, oid = ray[keep], ids[k[keep]]
    if not len(ray):
        return
    is_box = oid < town.n_boxes
    tp = np.full(len(ray), np.inf)
    nrm = np.zeros((len(ray), 3))
    rb, ob = ray[is_box], oid[is_box]
    tp[is_box], nrm[is_box] = _hit_boxes(o[rb], d[rb], town.box_lo[ob], town.box_hi[ob])
    rc, oc = ray[~is_box], oid[~is_box] - town.n_boxes
    tp[~is_box], nrm[~is_box] = _hit_cylinders(o[rc], d[rc], town.cyl_xy[oc], town.cyl_radius[oc],
                                               town.cyl_z[oc])
    np.minimum.at(t, ray, tp)
    win = np.isfinite(tp) & (tp == t[ray])
    obj[ray[win]] = oid[win]
    normal[ray[win]] = nrm[win]


def _hit_boxes(o: np.ndarray, d: np.ndarray, lo: np.ndarray,
               hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slab test: entry distance (inf for a miss or an origin inside) and the entry face normal."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
        t1, t2 = (lo - o) * inv, (hi - o) * inv
    tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
    axis = tmin.argmax(axis=1)
    tn = np.take_along_axis(tmin, axis[:, None], 1)[:, 0]
    tf = tmax.min(axis=1)
    hit = (tn <= tf) & (tn > 1e-6)
    n = np.zeros_like(d)
    n[np.arange(len(d)), axis] = -np.sign(d[np.arange(len(d)), axis])
    return np.where(hit, tn, np.inf), n


def _hit_cylinders(o: np.ndarray, d: np.ndarray, xy: np.ndarray, r: np.ndarray,
                   z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry distance into vertical capped cylinders (side or cap) and the normal there."""
    f = o[:, :2] - xy
    a = (d[:, :2] ** 2).sum(1)
    b = 2 * (f * d[:, :2]).sum(1)
    c = (f ** 2).sum(1) - r ** 2
    disc = b * b - 4 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        ts = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * np.maximum(a, 1e-18))
    zs = o[:, 2] + ts * d[:, 2]
    side = (disc >= 0) & (ts > 1e-6) & (zs >= z[:, 0]) & (zs <= z[:, 1])
    t_side = np.where(side, ts, np.inf)
    best = t_side.copy()
    n = np.zeros_like(d)
    hp = o[:, :2] + ts[:, None] * d[:, :2] - xy
    n[:, :2] = hp / np.maximum(np.linalg.norm(hp, axis=1, keepdims=True), 1e-12)
    for k, sign in ((0, -1.0), (1, 1.0)):
        with np.errstate(divide="ignore", invalid="ignore"):
            tc = (z[:, k] - o[:, 2]) / np.where(np.abs(d[:, 2]) < 1e-12, 1e-12, d[:, 2])
        pc = o[:, :2] + tc[:, None] * d[:, :2] - xy
        # The top cap (k = 0) faces up (−z), the bottom cap down; only rays coming from outside.
        cap = (tc > 1e-6) & ((pc ** 2).sum(1) <= r ** 2) & (sign * d[:, 2] < 0) & (tc < best)
        best = np.where(cap, tc, best)
        n[cap] = (0.0, 0.0, sign)
    return best, n
