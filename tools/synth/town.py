"""The procedural town: a street grid lined with box buildings, poles, trees and parked cars.

Coordinates are a local NED frame (x north, y east, z down) with the ground at z = 0; the world
(UTM northing, easting, down) is this frame shifted by `Town.origin`. Boxes are axis-aligned,
cylinders are vertical, so ray casting stays analytic.
"""

from __future__ import annotations

import hashlib
import itertools
from dataclasses import dataclass, replace

import numpy as np

# Object kinds: they pick the material of the camera, the LiDAR reflectivity and the radar response.
BUILDING, CAR, BARRIER, POLE, TRUNK, CROWN = 0, 1, 2, 3, 4, 5
KIND_NAMES = ("building", "car", "barrier", "pole", "trunk", "crown")

ROAD_HALF_WIDTH_M = 5.0
SIDEWALK_EDGE_M = 8.0
LANE_OFFSET_M = 2.0
PARKING_OFFSET_M = 4.0

# Oxford, from the real ins.csv row of FORMATS §1.8; ground altitude = INS altitude − INS height.
ORIGIN_NORTHING = 5735848.358489
ORIGIN_EASTING = 620057.410348
ORIGIN_LATITUDE = 51.760642
ORIGIN_LONGITUDE = -1.260381
GROUND_ALTITUDE_M = 114.24

_FACADES = np.array([
    [0.62, 0.30, 0.24], [0.80, 0.72, 0.58], [0.90, 0.88, 0.82], [0.55, 0.55, 0.58], [0.86, 0.78, 0.45],
    [0.45, 0.52, 0.62], [0.70, 0.45, 0.35], [0.35, 0.40, 0.35], [0.92, 0.62, 0.48], [0.60, 0.68, 0.72],
])
_CAR_COLOURS = np.array([
    [0.85, 0.85, 0.86], [0.10, 0.10, 0.12], [0.55, 0.05, 0.06], [0.10, 0.20, 0.50], [0.45, 0.46, 0.48],
    [0.80, 0.70, 0.20], [0.15, 0.40, 0.20], [0.95, 0.95, 0.95],
])


@dataclass(frozen=True)
class Town:
    """All static geometry of one town plus the objects that belong to one drive."""

    seed: int
    street_x: np.ndarray      # (nx+1,) x of the east-west streets' centre lines
    street_y: np.ndarray      # (ny+1,) y of the north-south streets' centre lines
    box_lo: np.ndarray        # (M, 3) min corner (z lo = −height)
    box_hi: np.ndarray        # (M, 3) max corner
    box_kind: np.ndarray      # (M,) int
    box_colour: np.ndarray    # (M, 3) albedo 0..1
    cyl_xy: np.ndarray        # (K, 2) axis position
    cyl_radius: np.ndarray    # (K,)
    cyl_z: np.ndarray         # (K, 2) z top (more negative) and z bottom
    cyl_kind: np.ndarray      # (K,)
    cyl_colour: np.ndarray    # (K, 3)

    @property
    def n_boxes(self) -> int:
        return int(self.box_lo.shape[0])

    @property
    def n_objects(self) -> int:
        return self.n_boxes + int(self.cyl_xy.shape[0])

    def kinds(self) -> np.ndarray:
        """Kind of every object id (boxes first, then cylinders)."""
        return np.concatenate([self.box_kind, self.cyl_kind])

    def colours(self) -> np.ndarray:
        """Albedo of every object id (boxes first, then cylinders)."""
        return np.concatenate([self.box_colour, self.cyl_colour])

    def heights(self) -> np.ndarray:
        """Top height above ground (m) of every object id."""
        return np.concatenate([-self.box_lo[:, 2], -self.cyl_z[:, 0]])

    def with_objects(self, other: Town) -> Town:
        """This town plus the boxes and cylinders of `other` (drive-specific objects)."""
        return replace(
            self,
            box_lo=np.concatenate([self.box_lo, other.box_lo]),
            box_hi=np.concatenate([self.box_hi, other.box_hi]),
            box_kind=np.concatenate([self.box_kind, other.box_kind]),
            box_colour=np.concatenate([self.box_colour, other.box_colour]),
            cyl_xy=np.concatenate([self.cyl_xy, other.cyl_xy]),
            cyl_radius=np.concatenate([self.cyl_radius, other.cyl_radius]),
            cyl_z=np.concatenate([self.cyl_z, other.cyl_z]),
            cyl_kind=np.concatenate([self.cyl_kind, other.cyl_kind]),
            cyl_colour=np.concatenate([self.cyl_colour, other.cyl_colour]),
        )

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        """Distance (m) from each (N, 3) point to the nearest surface (ground, box or cylinder)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        best = np.abs(p[:, 2])
        for lo, hi in zip(self.box_lo, self.box_hi, strict=True):
            best = np.minimum(best, np.abs(_box_sdf(p, lo, hi)))
        for xy, r, (zt, zb) in zip(self.cyl_xy, self.cyl_radius, self.cyl_z, strict=True):
            best = np.minimum(best, np.abs(_cylinder_sdf(p, xy, r, zt, zb)))
        return best


def _box_sdf(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Signed distance to an axis-aligned box."""
    c, h = (lo + hi) / 2, (hi - lo) / 2
    q = np.abs(p - c) - h
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)


def _cylinder_sdf(p: np.ndarray, xy: np.ndarray, r: float, z_top: float, z_bottom: float) -> np.ndarray:
    """Signed distance to a vertical capped cylinder."""
    dr = np.linalg.norm(p[:, :2] - xy, axis=1) - r
    dz = np.abs(p[:, 2] - (z_top + z_bottom) / 2) - (z_bottom - z_top) / 2
    q = np.stack([dr, dz], axis=1)
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)


def stable_hash(*parts: object) -> int:
    """A 63-bit hash of the parts that is the same in every process and Python version."""
    digest = hashlib.sha256("\x1f".join(str(p) for p in parts).encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


class _Builder:
    """Accumulates boxes and cylinders while a town is laid out."""

    def __init__(self) -> None:
        self.boxes: list[tuple[float, ...]] = []
        self.cyls: list[tuple[float, ...]] = []

    def box(self, x0: float, x1: float, y0: float, y1: float, height: float, kind: int,
            colour: np.ndarray) -> None:
        self.boxes.append((x0, y0, -height, x1, y1, 0.0, kind, *colour))

    def cylinder(self, x: float, y: float, radius: float, z_top: float, z_bottom: float, kind: int,
                 colour: np.ndarray) -> None:
        self.cyls.append((x, y, radius, z_top, z_bottom, kind, *colour))

    def town(self, seed: int, street_x: np.ndarray, street_y: np.ndarray) -> Town:
        b = np.array(self.boxes, dtype=np.float64).reshape(-1, 10)
        c = np.array(self.cyls, dtype=np.float64).reshape(-1, 9)
        return Town(
            seed=seed, street_x=street_x, street_y=street_y,
            box_lo=b[:, 0:3].copy(), box_hi=b[:, 3:6].copy(), box_kind=b[:, 6].astype(np.int64),
            box_colour=b[:, 7:10].copy(),
            cyl_xy=c[:, 0:2].copy(), cyl_radius=c[:, 2].copy(), cyl_z=c[:, 3:5].copy(),
            cyl_kind=c[:, 5].astype(np.int64), cyl_colour=c[:, 6:9].copy(),
        )


def build_town(seed: int, blocks: tuple[int, int] = (3, 3)) -> Town:
    """The static town of a seed: `blocks` = (north-south, east-west) count of city blocks."""
    rng = np.random.default_rng(stable_hash("town", seed))
    nx, ny = blocks
    street_x = np.concatenate([[0.0], np.cumsum(rng.uniform(62.0, 86.0, nx))])
    street_y = np.concatenate([[0.0], np.cumsum(rng.uniform(62.0, 86.0, ny))])
    b = _Builder()
    # One ring of blocks outside the grid too, so the outer streets have buildings on both sides.
    edges_x = [street_x[0] - 70.0, *street_x, street_x[-1] + 70.0]
    edges_y = [street_y[0] - 70.0, *street_y, street_y[-1] + 70.0]
    for x0, x1 in itertools.pairwise(edges_x):
        for y0, y1 in itertools.pairwise(edges_y):
            _block_buildings(b, rng, x0 + SIDEWALK_EDGE_M, x1 - SIDEWALK_EDGE_M,
                             y0 + SIDEWALK_EDGE_M, y1 - SIDEWALK_EDGE_M)
    _street_furniture(b, rng, street_x, street_y)
    slots = _parking_slots(seed, street_x, street_y)
    _parked_cars(b, rng, slots[rng.random(len(slots)) < 0.25])
    return b.town(seed, street_x, street_y)


def _block_buildings(b: _Builder, rng: np.random.Generator, x0: float, x1: float, y0: float,
                     y1: float) -> None:
    """Line the four sides of one block with buildings of varied width, depth, height and colour."""
    depth_max = min(x1 - x0, y1 - y0) / 2
    for side in range(4):
        along0, along1 = (y0, y1) if side < 2 else (x0, x1)
        pos = along0 + rng.uniform(0, 3)
        while pos < along1 - 4:
            width = min(rng.uniform(8, 24), along1 - pos)
            depth = min(rng.uniform(9, 18), depth_max)
            height = rng.choice([rng.uniform(5, 12), rng.uniform(10, 20), rng.uniform(18, 34)],
                                p=[0.5, 0.38, 0.12])
            setback = rng.uniform(0, 1.5)
            colour = np.clip(_FACADES[rng.integers(len(_FACADES))] + rng.normal(0, 0.05, 3), 0.05, 1)
            a0, a1 = pos, pos + width
            if side == 0:
                b.box(x0 + setback, x0 + setback + depth, a0, a1, height, BUILDING, colour)
            elif side == 1:
                b.box(x1 - setback - depth, x1 - setback, a0, a1, height, BUILDING, colour)
            elif side == 2:
                b.box(a0, a1, y0 + setback, y0 + setback + depth, height, BUILDING, colour)
            else:
                b.box(a0, a1, y1 - setback - depth, y1 - setback, height, BUILDING, colour)
            pos = a1 + (rng.uniform(1.5, 5) if rng.random() < 0.25 else 0.0)


def _segments(street_x: np.ndarray, street_y: np.ndarray) -> list[tuple[int, float, float, float]]:
    """Street segments between intersections: (axis, fixed coordinate, start, end) with axis 0 =
    the segment runs along x (a north-south street at fixed y), 1 = along y at fixed x."""
    out = []
    for y in street_y:
        for a, c in itertools.pairwise(street_x):
            out.append((0, float(y), float(a) + SIDEWALK_EDGE_M, float(c) - SIDEWALK_EDGE_M))
    for x in street_x:
        for a, c in itertools.pairwise(street_y):
            out.append((1, float(x), float(a) + SIDEWALK_EDGE_M, float(c) - SIDEWALK_EDGE_M))
    return out


def _at(axis: int, fixed: float, along: float, offset: float) -> tuple[float, float]:
    """(x, y) of a point `along` a segment, `offset` metres to the side of its centre line."""
    return (along, fixed + offset) if axis == 0 else (fixed + offset, along)


def _street_furniture(b: _Builder, rng: np.random.Generator, street_x: np.ndarray,
                      street_y: np.ndarray) -> None:
    """Lamp posts, sign poles and trees on the sidewalks."""
    for axis, fixed, start, end in _segments(street_x, street_y):
        for side in (-1.0, 1.0):
            pos = start + rng.uniform(2, 12)
            while pos < end - 2:
                x, y = _at(axis, fixed, pos, side * rng.uniform(5.6, 6.6))
                if rng.random() < 0.65:
                    height = rng.uniform(4.0, 9.0)
                    grey = rng.uniform(0.25, 0.6)
                    tint = np.array([grey, grey, grey]) + rng.normal(0, 0.03, 3)
                    b.cylinder(x, y, rng.uniform(0.1, 0.2), -height, 0.0, POLE, np.clip(tint, 0, 1))
                else:
                    trunk = rng.uniform(2.0, 3.0)
                    b.cylinder(x, y, rng.uniform(0.18, 0.3), -trunk, 0.0, TRUNK,
                               np.array([0.35, 0.25, 0.16]))
                    green = np.array([0.18, 0.42, 0.16]) + rng.normal(0, 0.04, 3)
                    b.cylinder(x, y, rng.uniform(1.2, 2.2), -trunk - rng.uniform(2.5, 5.0), -trunk, CROWN,
                               np.clip(green, 0, 1))
                pos += rng.uniform(12, 32)


def _parking_slots(seed: int, street_x: np.ndarray, street_y: np.ndarray) -> np.ndarray:
    """Parking slots along every kerb: rows of (axis, centre x, centre y, length), fixed by the seed."""
    rng = np.random.default_rng(stable_hash("parking-slots", seed))
    slots = []
    for axis, fixed, start, end in _segments(street_x, street_y):
        for side in (-1.0, 1.0):
            pos = start + 1.0
            while pos < end - 5.5:
                length = rng.uniform(3.9, 4.9)
                cx, cy = _at(axis, fixed, pos + length / 2, side * PARKING_OFFSET_M)
                slots.append((axis, cx, cy, length))
                pos += length + rng.uniform(0.8, 2.5)
    return np.array(slots, dtype=np.float64).reshape(-1, 4)


def _parked_cars(b: _Builder, rng: np.random.Generator, slots: np.ndarray) -> None:
    """A car of random size and colour in each of the given parking slots."""
    for axis, cx, cy, length in slots:
        width, height = rng.uniform(1.65, 1.9), rng.uniform(1.35, 1.7)
        hx, hy = (length / 2, width / 2) if axis == 0 else (width / 2, length / 2)
        colour = _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))]
        b.box(cx - hx, cx + hx, cy - hy, cy + hy, height, CAR, colour)


def drive_objects(town: Town, drive: str) -> Town:
    """The objects of one drive: other parked cars and a few road-works barriers (not in other drives)."""
    rng = np.random.default_rng(stable_hash("drive-objects", town.seed, drive))
    b = _Builder()
    slots = _parking_slots(town.seed, town.street_x, town.street_y)
    occupied = _occupied(town, slots)
    _parked_cars(b, rng, slots[~occupied & (rng.random(len(slots)) < 0.3)])
    segments = _segments(town.street_x, town.street_y)
    for k in rng.choice(len(segments), size=min(6, len(segments)), replace=False):
        axis, fixed, start, end = segments[int(k)]
        pos = rng.uniform(start + 3, end - 6)
        side = rng.choice([-1.0, 1.0])
        colour = np.array([0.95, 0.45, 0.05]) if rng.random() < 0.5 else np.array([0.95, 0.85, 0.1])
        for n in range(int(rng.integers(2, 5))):
            cx, cy = _at(axis, fixed, pos + 1.6 * n, side * 6.2)
            b.box(cx - 0.7, cx + 0.7, cy - 0.7, cy + 0.7, rng.uniform(0.9, 1.3), BARRIER, colour)
    return town.with_objects(b.town(town.seed, town.street_x, town.street_y))


def _occupied(town: Town, slots: np.ndarray) -> np.ndarray:
    """Which parking slots already hold one of the town's own cars."""
    cars = town.box_kind == CAR
    centres = (town.box_lo[cars, :2] + town.box_hi[cars, :2]) / 2
    if not len(centres):
        return np.zeros(len(slots), dtype=bool)
    d = np.linalg.norm(slots[:, None, 1:3] - centres[None], axis=2)
    return d.min(axis=1) < 0.5
