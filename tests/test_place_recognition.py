"""The place-recognition baseline's descriptors and retrieval, on scenes whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from unloc_core import place_recognition as pr
from unloc_core.frames import ImageFrame, LidarFrame, RadarFrame

S = pr.DescriptorSettings()


def scene(seed: int, n: int = 4000) -> np.ndarray:
    """Points of a random 'street': walls of random height at random places, z-down like a Velodyne."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-40, 40, (30, 2))
    heights = rng.uniform(1, 8, 30)
    k = rng.integers(0, 30, n)
    xy = centres[k] + rng.normal(0, 0.5, (n, 2))
    z = -rng.uniform(0, 1, n) * heights[k] + 1.9  # z down: the ground 1.9 m below the sensor
    return np.column_stack([xy, z, rng.uniform(0, 1, n)]).astype(np.float32)


def test_scan_context_takes_the_highest_point_per_bin() -> None:
    pts = np.array([[5.0, 0.1, 1.0, 0], [5.0, 0.1, -2.0, 0], [5.0, 0.1, 0.5, 0], [30.0, -10.0, 1.5, 0]],
                   dtype=np.float32)
    d = pr.scan_context(pts, S)
    assert d.shape == (20, 60)
    ring, sector = int(5.0 / 50 * 20), int((np.arctan2(0.1, 5.0) + np.pi) / (2 * np.pi) * 60)
    # heights are -z above the lowest return (-1.5 m): the highest of the three is 2 m, so 3.5 above
    assert d[ring, sector] == pytest.approx(3.5 + 1e-3, abs=1e-5)
    assert np.count_nonzero(d) == 2


def test_lidar_retrieval_finds_the_same_place_also_turned() -> None:
    db = np.stack([pr.scan_context(scene(s), S) for s in range(8)])
    turned = scene(5)
    angle = 2 * np.pi / 60 * 7  # seven sectors
    c, s = np.cos(angle), np.sin(angle)
    turned[:, :2] = turned[:, :2] @ np.array([[c, -s], [s, c]], dtype=np.float32).T
    noisy = scene(2)[::2]  # half the returns dropped
    q = np.stack([pr.scan_context(turned, S), pr.scan_context(noisy, S)])
    sim = pr.similarity("lidar", q, db)
    assert sim.shape == (2, 8)
    assert list(sim.argmax(axis=1)) == [5, 2]
    assert sim[0, 5] > 0.9


def test_radar_and_camera_descriptors_retrieve_their_place() -> None:
    rng = np.random.default_rng(1)
    az = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    scans = [rng.uniform(0, 0.2, (400, 1500)).astype(np.float32) for _ in range(5)]
    db = np.stack([pr.describe("radar", RadarFrame(f, az, 0, 0.0432), S) for f in scans])
    q = pr.describe("radar", RadarFrame(np.roll(scans[3], 40, axis=0) + 0.01, az, 0, 0.0432), S)
    assert db.shape == (5, S.radar_azimuths, S.radar_bins)
    assert pr.similarity("radar", q[None], db).argmax() == 3
    images = [rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(5)]
    dbi = np.stack([pr.describe("mono_left", ImageFrame(im, 0, "rgb8"), S) for im in images])
    darker = (images[1] * 0.7).astype(np.uint8)  # another day's light: correlation ignores gain
    qi = pr.describe("mono_left", ImageFrame(darker, 0, "rgb8"), S)
    assert pr.similarity("camera", qi[None], dbi).argmax() == 1
    with pytest.raises(ValueError, match="mono_left: no descriptor for a LidarFrame"):
        pr.describe("mono_left", LidarFrame(scene(0), 0), S, modality=pr.Modality.CAMERA)


def test_fused_retrieval_sums_standardised_similarities() -> None:
    # sensor a says row 0 weakly, sensor b says row 2 strongly: the sum follows the clearer sensor
    a = np.array([[0.50, 0.49, 0.48, 0.47]])
    b = np.array([[0.1, 0.1, 0.9, 0.1]])
    r = pr.retrieve({"a": a, "b": b}, ["a", "b"])
    assert r.best.tolist() == [2]
    assert pr.retrieve({"a": a, "b": b}, ["a"]).best.tolist() == [0]
    z = pr.standardise(b)
    assert z.mean() == pytest.approx(0.0, abs=1e-9) and z.std() == pytest.approx(1.0)
    with pytest.raises(ValueError, match="empty sensor set"):
        pr.retrieve({"a": a}, [])
