"""Preprocessing values: cylinder voxels and features, radar polar to Cartesian, demosaic, collate."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from unloc_core.config import preset
from unloc_core.frames import ImageFrame, LidarFrame, RadarFrame
from unloc_core.preprocess import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    Preprocessor,
    cylinder_features,
    radar_to_cartesian,
)

CFG = preset("small", z_range=(-4.0, 2.0))  # grid 48 x 36 x 16 over rho 0-50 m, theta -pi..pi, z -4..2 m


def test_cylinder_voxels_features_and_border_clipping() -> None:
    pts = np.array([
        [10.0, 0.0, -1.0, 0.5],     # rho 10, theta 0
        [0.0, -20.0, 1.9, 0.25],    # rho 20, theta -pi/2
        [80.0, 0.0, 9.0, 1.0],      # beyond rho and z: clipped into the border voxels
        [-5.0, -1e-6, -7.0, 0.0],   # theta just above -pi, z below the grid
    ], dtype=np.float32)
    feats, vox = cylinder_features(pts, CFG)
    assert feats.shape == (4, 9) and vox.dtype == np.int64
    d_rho, d_th, d_z = 50 / 48, 2 * np.pi / 36, 6 / 16
    assert tuple(vox[0]) == (int(10 / d_rho), 18, int(3.0 / d_z))
    assert tuple(vox[1]) == (int(20 / d_rho), int((np.pi / 2) / d_th), int(5.9 / d_z))
    assert tuple(vox[2]) == (47, 18, 15)
    assert tuple(vox[3]) == (int(5 / d_rho), 0, 0)
    # features: offset from the voxel centre, rho theta z, x, y, intensity
    np.testing.assert_allclose(feats[0, 3:6], [10.0, 0.0, -1.0], atol=1e-6)
    centre_rho = (vox[0, 0] + 0.5) * d_rho
    np.testing.assert_allclose(feats[0, 0], 10.0 - centre_rho, atol=1e-5)
    np.testing.assert_allclose(feats[1, 6:9], [0.0, -20.0, 0.25])
    assert np.all(np.abs(feats[:2, 0]) <= d_rho / 2 + 1e-5)


def test_lidar_prepare_drops_nan_and_subsamples_deterministically() -> None:
    rng = np.random.default_rng(0)
    pts = rng.uniform(-20, 20, (5000, 4)).astype(np.float32)
    pts[::7, 1] = np.nan
    pre = Preprocessor(CFG.with_(point_selection="index"))
    a = pre.prepare("velodyne_left", LidarFrame(pts, 5))
    b = pre.prepare("velodyne_left", LidarFrame(pts, 5))
    assert a.sensor == "velodyne_left" and a.timestamp_ns == 5
    assert a.tensors["features"].shape == (CFG.max_points, 9)
    assert torch.isfinite(a.tensors["features"]).all()
    assert torch.equal(a.tensors["features"], b.tensors["features"])
    batch = pre.collate("velodyne_left", [a, b])
    assert batch.size == 2 and batch.tensors["coords"].shape == (2 * CFG.max_points, 4)
    assert batch.tensors["coords"][:, 0].tolist() == [0] * CFG.max_points + [1] * CFG.max_points


def test_radar_polar_to_cartesian_geometry() -> None:
    az = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    fft = np.zeros((400, 1000), np.float32)
    bin_20m = round((20.0 - 0.0432 / 2) / 0.0432)
    fft[np.r_[0:3, 397:400], bin_20m - 12:bin_20m + 12] = 1.0  # a target 20 m straight ahead
    fft[96:105, bin_20m - 12:bin_20m + 12] = 0.7  # azimuth pi/2: 20 m to the right
    frame = RadarFrame(fft, az, 1, 0.0432)
    cart = radar_to_cartesian(frame, 1.0, 96)
    assert cart.shape == (96, 96) and cart.dtype == np.float32
    # x forward is up: 20 m ahead sits 20 px above the centre (47.5), in the middle column
    assert cart[27:29, 47:49].max() > 0.9
    assert cart[67:69, 47:49].max() < 1e-6  # nothing behind
    # y right is to the right: azimuth pi/2 at 20 m lands at column 47.5 + 20
    assert 0.3 < cart[47:49, 67:69].max() <= 0.7 + 1e-6
    assert cart[47:49, 27:29].max() < 1e-6
    x = Preprocessor(CFG.with_(radar_norm="fixed")).prepare("radar", frame).tensors["image"]
    assert x.shape == (1, 96, 96)
    assert float(x.max()) == pytest.approx((1.0 - 0.5) / 0.25, abs=0.05)


def test_bayer_demosaic_keeps_colour_and_bad_images_fail() -> None:
    rgb = np.zeros((64, 64, 3), np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 200, 100, 30
    mosaic = {}
    m = np.zeros((64, 64), np.uint8)
    m[0::2, 0::2], m[0::2, 1::2], m[1::2, 0::2], m[1::2, 1::2] = 200, 100, 100, 30
    mosaic["bayer_rggb8"] = m.copy()
    g = np.zeros((64, 64), np.uint8)
    g[0::2, 0::2], g[0::2, 1::2], g[1::2, 0::2], g[1::2, 1::2] = 100, 30, 200, 100
    mosaic["bayer_gbrg8"] = g
    pre = Preprocessor(CFG)
    expected = (np.array([200, 100, 30], np.float32) / 255 - IMAGENET_MEAN) / IMAGENET_STD
    for enc, img in mosaic.items():
        x = pre.prepare("mono_left", ImageFrame(img, 1, enc)).tensors["image"]
        assert x.shape == (3, 96, 96)
        np.testing.assert_allclose(x[:, 48, 48].numpy(), expected, atol=0.03, err_msg=enc)
    x = pre.prepare("C2", ImageFrame(rgb[..., ::-1].copy(), 1, "bgr8")).tensors["image"]
    np.testing.assert_allclose(x[:, 10, 10].numpy(), expected, atol=0.03)
    with pytest.raises(ValueError, match="mono_left: unsupported image encoding 'yuv422'"):
        pre.prepare("mono_left", ImageFrame(m, 1, "yuv422"))
    with pytest.raises(ValueError, match="mono_right: image dtype must be uint8"):
        pre.prepare("mono_right", ImageFrame(m.astype(np.float32), 1, "bayer_rggb8"))
    with pytest.raises(ValueError, match=r"radar: 3 azimuths for 400 fft rows"):
        pre.prepare("radar", RadarFrame(np.zeros((400, 50), np.float32), np.zeros(3), 1))


def test_radar_nan_power_does_not_propagate() -> None:
    az = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    fft = np.full((400, 1000), 0.5, np.float32)
    fft[10:20, 100:200] = np.nan
    fft[200, 300] = np.inf
    x = Preprocessor(CFG.with_(radar_norm="fixed")).prepare("radar", RadarFrame(fft, az, 1, 0.0432))
    x = x.tensors["image"]
    assert torch.isfinite(x).all()
    assert float(x.abs().max()) <= (1.0 - 0.5) / 0.25 + 1e-6
    y = Preprocessor(CFG).prepare("radar", RadarFrame(fft, az, 1, 0.0432)).tensors["image"]
    assert torch.isfinite(y).all()


def test_voxel_selection_is_tied_to_geometry_not_to_the_array_order() -> None:
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-30, 30, (20000, 2)), rng.uniform(-2, 3, 20000),
                           rng.uniform(0, 1, 20000)]).astype(np.float32)
    pre = Preprocessor(CFG)  # voxel selection, 4 x max_points candidates
    full = pre.prepare("L1", LidarFrame(pts, 0)).tensors["features"]
    assert full.shape == (CFG.point_candidates * CFG.max_points, 9)

    def kept(features: torch.Tensor) -> set[tuple[float, ...]]:
        rows = pre.collate("L1", [replace_features(features)]).tensors["features"]
        return {tuple(r) for r in rows[:, 5:8].tolist()}

    def replace_features(f: torch.Tensor):
        from unloc_core.preprocess import SensorInput, cylinder_features, point_rows
        from unloc_core.sensors import Modality
        voxels = torch.from_numpy(cylinder_features(point_rows(f.numpy()), CFG)[1])
        return SensorInput("velodyne_left", Modality.LIDAR, {"features": f, "voxels": voxels}, 0)

    base = kept(full)
    assert len(base) == CFG.max_points
    # A dropped return changes at most one kept point: its cube's representative.
    dropped = pre.prepare("L1", LidarFrame(np.delete(pts, 17, axis=0), 0)).tensors["features"]
    assert len(base - kept(dropped)) <= 1
    # The old selection by array index replaces about half of them.
    old = Preprocessor(CFG.with_(point_selection="index"))
    a = {tuple(r) for r in old.prepare("L1", LidarFrame(pts, 0)).tensors["features"][:, 5:8].tolist()}
    b = {tuple(r) for r in old.prepare("L1", LidarFrame(np.delete(pts, 17, axis=0), 0))
         .tensors["features"][:, 5:8].tolist()}
    assert len(a - b) > CFG.max_points // 3
    # Shuffling the returns keeps the same cubes (each may be represented by another of its returns);
    # training draws other subsets of the candidates.
    shuffled = pre.prepare("L1", LidarFrame(pts[rng.permutation(len(pts))], 0)).tensors["features"]

    def cubes(points: set[tuple[float, ...]]) -> set[tuple[int, ...]]:
        return {tuple(np.floor(np.array([x, y, z]) / CFG.point_voxel_m).astype(int)) for z, x, y in points}

    assert cubes(kept(shuffled)) == cubes(base)
    gen = torch.Generator().manual_seed(0)
    item = pre.prepare("L1", LidarFrame(pts, 0))
    one = pre.collate("L1", [item], gen).tensors["features"]
    two = pre.collate("L1", [item], gen).tensors["features"]
    assert one.shape == two.shape == (CFG.max_points, 9) and not torch.equal(one, two)


def test_points_are_turned_z_up_and_radar_scans_standardised() -> None:
    pts = np.array([[10.0, 2.0, 1.5, 0.3]], dtype=np.float32)  # 1.5 m below a z-down sensor
    feats = Preprocessor(CFG).prepare("L1", LidarFrame(pts, 0)).tensors["features"]
    np.testing.assert_allclose(feats[0, 5:9].numpy(), [-1.5, 10.0, -2.0, 0.3])  # z, x, y, intensity
    legacy = Preprocessor(CFG.with_(lidar_z_up=False)).prepare("L1", LidarFrame(pts, 0))
    np.testing.assert_allclose(legacy.tensors["features"][0, 5].item(), 1.5)
    az = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    fft = np.full((400, 1000), 0.03, np.float32)
    fft[50:80, 100:300] = 0.2
    img = Preprocessor(CFG).prepare("radar", RadarFrame(fft, az, 1, 0.0432)).tensors["image"]
    assert abs(float(img.mean())) < 1e-4 and float(img.std()) == pytest.approx(1.0, abs=1e-3)
    fixed = Preprocessor(CFG.with_(radar_norm="fixed")).prepare("radar", RadarFrame(fft, az, 1, 0.0432))
    assert float(fixed.tensors["image"].max()) == pytest.approx((0.2 - 0.5) / 0.25, abs=1e-3)
