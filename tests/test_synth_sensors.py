"""The simulated sensors: LiDAR returns lie on the surfaces they hit, radar power sits at the walls,
cameras see what is in front of them, and the ray caster agrees with brute force."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tools.fixtures.oxford import velodyne_png_array  # noqa: E402
from tools.synth import camera, lidar, radar, raycast  # noqa: E402
from tools.synth.drive import DriveSpec, build_world  # noqa: E402
from tools.synth.rig import sensor_poses  # noqa: E402
from unloc_stream.datasets.velodyne import parse_image, raw_to_points  # noqa: E402

SPEC = DriveSpec(seed=5, drive="sensors", duration_s=20.0)


def test_ray_casting_matches_brute_force() -> None:
    town = build_world(SPEC).town
    rng = np.random.default_rng(1)
    origin = np.array([40.0, 2.0, -1.9])
    d = rng.normal(size=(3000, 3)) * [1, 1, 0.3]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    hits = raycast.cast(town, origin, d, 120.0)
    n = len(d)
    o = np.broadcast_to(origin, (n, 3))
    best = np.where(d[:, 2] > 0, -origin[2] / np.maximum(d[:, 2], 1e-12), np.inf)
    for k in range(town.n_boxes):
        t, _ = raycast._hit_boxes(o, d, np.broadcast_to(town.box_lo[k], (n, 3)),
                                  np.broadcast_to(town.box_hi[k], (n, 3)))
        best = np.minimum(best, t)
    for k in range(len(town.cyl_xy)):
        t, _ = raycast._hit_cylinders(o, d, np.broadcast_to(town.cyl_xy[k], (n, 2)),
                                      np.full(n, town.cyl_radius[k]), np.broadcast_to(town.cyl_z[k], (n, 2)))
        best = np.minimum(best, t)
    best[best > 120] = np.inf
    assert np.isfinite(hits.t).mean() > 0.5
    assert np.array_equal(np.isfinite(best), np.isfinite(hits.t))
    fin = np.isfinite(best)
    assert np.allclose(best[fin], hits.t[fin])
    assert len(set(hits.obj[hits.obj >= 0].tolist())) > 20


def test_lidar_returns_lie_on_the_surface_they_hit() -> None:
    world = build_world(SPEC)
    n = 120
    times = 5.0 + np.arange(n) * (lidar.SWEEP_PERIOD_S / n)
    az = np.arange(n) * 2 * np.pi / n
    ranges, inten = lidar.sweep(world.town, world.traj, "velodyne_right", times, az,
                                np.random.default_rng(0), lidar.NO_NOISE)
    assert (ranges > 0).mean() > 0.8 and inten[ranges > 0].min() >= 1
    # Through the real file layout and the converter's decoder, then into the world.
    t_us = np.round(times * 1e6).astype(np.int64)
    scan = parse_image(velodyne_png_array(ranges, inten, az, t_us), "synthetic")
    pts = raw_to_points(scan, int(t_us[0]))
    assert len(pts) == int((ranges > 1.0).sum())
    col = np.tile(np.arange(n), 32)[(ranges > 1.0).reshape(-1)]
    rot, pos = sensor_poses(world.traj, "velodyne_right", (t_us[col]) / 1e6)
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], 1).astype(np.float64)
    world_pts = pos + np.einsum("nij,nj->ni", rot, xyz)
    dist = world.town.surface_distance(world_pts)
    # float32 points, 2 mm range ticks and 0.01° azimuth ticks: within a few centimetres.
    assert np.percentile(dist, 99) < 0.02 and dist.max() < 0.05
    # A point moved by one metre along its ray is off the surface.
    ray = (world_pts - pos) / np.linalg.norm(world_pts - pos, axis=1, keepdims=True)
    assert np.median(world.town.surface_distance(world_pts + ray)) > 0.3


def test_lidar_noise_and_dropouts() -> None:
    world = build_world(SPEC)
    n = 96
    times = 6.0 + np.arange(n) * (lidar.SWEEP_PERIOD_S / n)
    az = np.arange(n) * 2 * np.pi / n
    clean, _ = lidar.sweep(world.town, world.traj, "velodyne_left", times, az, np.random.default_rng(0),
                           lidar.NO_NOISE)
    noisy, _ = lidar.sweep(world.town, world.traj, "velodyne_left", times, az, np.random.default_rng(0))
    both = (clean > 0) & (noisy > 0)
    assert 0.005 < np.std(noisy[both] - clean[both]) < 0.03
    assert 0.005 < ((clean > 0) & (noisy == 0)).sum() / (clean > 0).sum() < 0.04


def test_radar_power_peaks_at_the_first_wall() -> None:
    world = build_world(SPEC)
    t0 = SPEC.start_time_us()
    stamps = radar.azimuth_times(t0 + 5_000_000, np.random.default_rng(2))
    fft = radar.scan(world.town, world.traj, stamps, t0, np.random.default_rng(3))
    assert fft.shape == (400, 3768)
    rot, pos = sensor_poses(world.traj, "radar", (stamps - t0) / 1e6)
    alpha = 2 * np.pi * radar.encoder_values() / radar.ENCODER_SIZE
    d = np.einsum("nij,nj->ni", rot, np.stack([np.cos(alpha), np.sin(alpha), 0 * alpha], 1))
    d[:, 2] = 0
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = pos.copy()
    o[:, 2] = -1.0   # below every roof, above the kerb: where the walls are
    hits = raycast.cast(world.town, o, d, 150.0)
    near = np.isfinite(hits.t) & (hits.t > 5) & (hits.t < 60) & (hits.obj >= 0)
    near &= world.town.kinds()[np.maximum(hits.obj, 0)] == 0
    assert near.sum() > 40
    rows = np.nonzero(near)[0]
    bins = (hits.t[rows] / radar.BIN_M).astype(int)
    at_wall = np.array([fft[r, max(b - 8, 0):b + 12].max() for r, b in zip(rows, bins, strict=True)])
    background = np.median(fft[:, 100:])
    assert np.mean(at_wall > background + 40) > 0.8


def test_cameras_see_sky_above_and_street_below() -> None:
    world = build_world(SPEC)
    img = camera.render(world.town, world.traj, "mono_rear", 4.0, 64, 64, world.light,
                        np.random.default_rng(0), pixel_noise=0.0)
    assert img.shape == (64, 64, 3)
    top, bottom = img[:6].astype(float), img[-6:].astype(float)
    # Sky is bright and blue-ish; the road right behind the car is dark grey.
    assert top[..., 2].mean() > top[..., 0].mean() + 10 and top.mean() > bottom.mean() + 30
    assert bottom.mean() < 110 and np.abs(bottom[..., 0] - bottom[..., 2]).mean() < 20
    left = camera.render(world.town, world.traj, "mono_left", 4.0, 64, 64, world.light,
                         np.random.default_rng(0), pixel_noise=0.0)
    assert np.abs(left.astype(int) - img.astype(int)).mean() > 20
