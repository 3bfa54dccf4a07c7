"""Localizer over every subset of the six sensors, checkpoints, bad input, the small preset overfitting."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
import torch

from unloc_core.checkpoint import load_checkpoint, save_checkpoint
from unloc_core.config import preset
from unloc_core.frames import ImageFrame, LidarFrame, RadarFrame
from unloc_core.geometry import quat_mean, rotation_error_deg
from unloc_core.localizer import Localizer
from unloc_core.loss import PoseLoss
from unloc_core.model import UnLoc
from unloc_core.normalize import PoseNormalizer
from unloc_core.preprocess import Preprocessor
from unloc_stream.rig import default_sensors, paper_sensors

CFG = preset("small")
PAPER_SENSORS = paper_sensors()
SENSOR_SET = default_sensors().subset(PAPER_SENSORS)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _lidar(rng: np.random.Generator, t: int, n: int = 300) -> LidarFrame:
    pts = np.c_[rng.uniform(-30, 30, (n, 2)), rng.uniform(-2.5, 1.5, n), rng.uniform(0, 1, n)]
    return LidarFrame(pts.astype(np.float32), t)


def _camera(rng: np.random.Generator, t: int) -> ImageFrame:
    return ImageFrame(rng.integers(0, 256, (64, 80), dtype=np.uint8), t, "bayer_rggb8")


def _radar(rng: np.random.Generator, t: int) -> RadarFrame:
    fft = rng.uniform(0, 1, (100, 200)).astype(np.float32)
    return RadarFrame(fft, np.linspace(0, 2 * np.pi, 100, endpoint=False), t, 0.3)


def _frames(seed: int, t0: int = 1_000_000_000) -> dict[str, object]:
    rng = np.random.default_rng(seed)
    make = {"velodyne_left": _lidar, "velodyne_right": _lidar, "mono_left": _camera,
            "mono_right": _camera, "mono_rear": _camera, "radar": _radar}
    return {s: make[s](rng, t0 + 1000 * i) for i, s in enumerate(PAPER_SENSORS)}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "small.pt"
    norm = PoseNormalizer((620000.0, 5735000.0, -110.0), 250.0)
    save_checkpoint(path, UnLoc(CFG, SENSOR_SET), norm, SENSOR_SET, {"note": "untrained"})
    return path


def test_every_non_empty_subset_of_six_sensors_predicts(checkpoint: Path) -> None:
    loc = Localizer.from_checkpoint(checkpoint, device="cpu")
    assert loc.model_id.startswith("sha256:") and len(loc.model_id) == 7 + 16
    frames = _frames(1)
    full = loc.predict(frames)
    assert set(full.per_sensor) == set(PAPER_SENSORS)
    assert full.combination == "L1+L2+C1+C2+C3+R"
    assert full.fused.timestamp_ns == max(f.timestamp_ns for f in frames.values())
    subsets = [c for r in range(1, 7) for c in itertools.combinations(PAPER_SENSORS, r)]
    assert len(subsets) == 63
    # all 63 subsets in one call: same-sensor inputs of different subsets share one network batch
    preds = loc.predict_batch([{s: frames[s] for s in subset} for subset in subsets])
    for subset, pred in zip(subsets, preds, strict=True):
        assert list(pred.per_sensor) == list(subset)
        assert pred.fused.sensors == {s: frames[s].timestamp_ns for s in subset}
        for s in subset:
            # late fusion: a sensor's own pose does not depend on the others selected
            np.testing.assert_allclose(pred.per_sensor[s].position, full.per_sensor[s].position,
                                       atol=1e-2)
            assert pred.per_sensor[s].timestamp_ns == frames[s].timestamp_ns
        mean = np.mean([pred.per_sensor[s].position for s in subset], axis=0)
        np.testing.assert_allclose(pred.fused.position, mean, atol=1e-6)
        q = quat_mean(np.stack([pred.per_sensor[s].orientation_xyzw for s in subset]))
        assert rotation_error_deg(pred.fused.orientation_xyzw, q) < 1e-5  # acos floor: ~2e-6° for q, q
        assert abs(np.linalg.norm(pred.fused.orientation_xyzw) - 1) < 1e-9
    for subset in (("mono_rear",), ("velodyne_right", "radar"), ("velodyne_left", "mono_left", "mono_right")):
        single = loc.predict(frames, sensors=list(subset))
        assert single.combination == "+".join(SENSOR_SET.short_name(s) for s in subset)
        batched = preds[subsets.index(subset)].fused.position
        np.testing.assert_allclose(single.fused.position, batched, atol=1e-2)
    # positions come back in the world frame through the normaliser (offset ~ 620 km)
    assert abs(full.fused.position[0] - 620000.0) < 250.0 * 50
    paced = loc.predict(frames, sensors=["L1", "R"], pace="radar")
    assert paced.fused.timestamp_ns == frames["radar"].timestamp_ns
    assert paced.combination == "L1+R"


def test_checkpoint_held_out_errors_weight_the_fused_pose(checkpoint: Path, tmp_path: Path) -> None:
    ckpt = load_checkpoint(checkpoint)
    errors = {s: {"t_mean_m": 1.0 + 10 * i, "r_mean_deg": 1.0 + i, "count": 5.0}
              for i, s in enumerate(PAPER_SENSORS)}
    weighted_path = tmp_path / "weighted.pt"
    save_checkpoint(weighted_path, ckpt.build_model(), ckpt.normalizer, SENSOR_SET,
                    {"history": [{"epoch": 1, "validation": errors}]})
    frames = _frames(5)
    weighted = Localizer.from_checkpoint(weighted_path, device="cpu")
    assert weighted.fusion.mode == "weighted"
    pred = weighted.predict(frames)
    names = list(pred.per_sensor)
    want_p, want_q = weighted.fusion.fuse(names, np.stack([pred.per_sensor[s].position for s in names]),
                                          np.stack([pred.per_sensor[s].orientation_xyzw for s in names]))
    np.testing.assert_allclose(pred.fused.position, want_p, atol=1e-9)
    assert rotation_error_deg(pred.fused.orientation_xyzw, want_q) < 1e-5
    mean = Localizer.from_checkpoint(weighted_path, device="cpu", fusion="mean").predict(frames)
    np.testing.assert_allclose(mean.fused.position, np.mean([pred.per_sensor[s].position for s in names], 0),
                               atol=1e-6)
    assert np.linalg.norm(mean.fused.position - pred.fused.position) > 1e-3
    assert Localizer.from_checkpoint(checkpoint, device="cpu").fusion.mode == "mean"  # no held-out errors
    with pytest.raises(ValueError, match="weighted fusion needs"):
        Localizer.from_checkpoint(checkpoint, device="cpu", fusion="weighted")


def test_predict_batch_equals_single_predictions(checkpoint: Path) -> None:
    loc = Localizer.from_checkpoint(checkpoint, device="auto")
    sets = [_frames(s, t0=10_000 * s) for s in (2, 3, 4)]
    batch = loc.predict_batch(sets, sensors=["velodyne_left", "mono_left", "radar"])
    assert len(batch) == 3
    for fs, pb in zip(sets, batch, strict=True):
        single = loc.predict(fs, sensors=["velodyne_left", "mono_left", "radar"])
        np.testing.assert_allclose(pb.fused.position, single.fused.position, rtol=1e-5, atol=1e-3)
        assert pb.fused.timestamp_ns == single.fused.timestamp_ns
    first, second = (b.per_sensor["mono_left"].position for b in batch[:2])
    assert not np.allclose(first, second)


def test_checkpoint_round_trip_and_mismatch(checkpoint: Path, tmp_path: Path) -> None:
    ck = load_checkpoint(checkpoint)
    assert ck.config == CFG and ck.sensors == PAPER_SENSORS and ck.meta == {"note": "untrained"}
    assert Localizer.from_checkpoint(checkpoint, device="cpu").model_id == ck.model_id
    other = UnLoc(CFG, SENSOR_SET)
    with torch.no_grad():
        other.load_state_dict(ck.state_dict)
        other.modality_encoding[0, 0] += 1.0
    assert save_checkpoint(tmp_path / "other.pt", other, ck.normalizer, SENSOR_SET) != ck.model_id
    assert load_checkpoint(tmp_path / "other.pt").sensors == PAPER_SENSORS
    assert SENSOR_SET.subset(["L1"]).names == ("velodyne_left",)
    assert ck.normalizer.scale == 250.0
    model = ck.build_model()
    key = "regression.trans_head.1.weight"
    torch.testing.assert_close(model.regression.trans_head[1].weight, ck.state_dict[key])
    obj = torch.load(checkpoint, weights_only=True)
    bad = tmp_path / "bad.pt"
    torch.save({**obj, "version": 99}, bad)
    with pytest.raises(ValueError, match="format version 99"):
        load_checkpoint(bad)
    torch.save({**obj, "config": {**obj["config"], "feature_dim": 64}}, bad)
    with pytest.raises(ValueError, match="weights do not match its config"):
        Localizer.from_checkpoint(bad)
    torch.save({"weights": 1}, bad)
    with pytest.raises(ValueError, match="not an unloc checkpoint"):
        load_checkpoint(bad)
    bad.write_bytes(b"garbage")
    with pytest.raises(ValueError, match=r"bad\.pt: not a readable"):
        load_checkpoint(bad)
    assert not list(tmp_path.glob("*.partial"))


def test_bad_input_names_the_sensor(checkpoint: Path) -> None:
    loc = Localizer.from_checkpoint(checkpoint, device="cpu")
    frames = _frames(5)
    with pytest.raises(ValueError, match=r"velodyne_left: frame has zero points"):
        loc.predict({"velodyne_left": LidarFrame(np.zeros((0, 4), np.float32), 1)})
    nan = np.full((50, 4), np.nan, np.float32)
    with pytest.raises(ValueError, match="velodyne_right: frame has no finite points"):
        loc.predict({"velodyne_right": LidarFrame(nan, 1)})
    with pytest.raises(ValueError, match="mono_left: bayer_rggb8 image must have 1 channel"):
        loc.predict({"mono_left": ImageFrame(np.zeros((32, 32, 3), np.uint8), 1, "bayer_rggb8")})
    with pytest.raises(ValueError, match="mono_rear: rgb8 image must have 3 channels"):
        loc.predict({"mono_rear": ImageFrame(np.zeros((32, 32, 4), np.uint8), 1, "rgb8")})
    with pytest.raises(ValueError, match="unknown sensor 'sonar'"):
        loc.predict({"sonar": frames["radar"]})
    with pytest.raises(ValueError, match="unknown sensor 'X9'"):
        loc.predict(frames, sensors=["X9"])
    with pytest.raises(ValueError, match="empty sensor set"):
        loc.predict({})
    with pytest.raises(ValueError, match="empty sensor set"):
        loc.predict(frames, sensors=[])
    with pytest.raises(ValueError, match="radar: expected a RadarFrame"):
        loc.predict({"radar": frames["mono_left"]})
    # NaN points are dropped, not propagated
    pts = _lidar(np.random.default_rng(6), 7).points.copy()
    clean = loc.predict({"velodyne_left": LidarFrame(pts, 7)})
    dirty_pts = np.concatenate([pts, np.full((20, 4), np.nan, np.float32)])
    dirty_pts[3, 0] = np.inf
    pre = Preprocessor(CFG)
    kept = pre.prepare("velodyne_left", LidarFrame(dirty_pts, 7)).tensors["features"]
    assert kept.shape[0] == len(pts) - 1 and torch.isfinite(kept).all()
    dirty = loc.predict({"velodyne_left": LidarFrame(dirty_pts, 7)})
    assert np.isfinite(dirty.fused.position).all()
    assert np.linalg.norm(dirty.fused.position - clean.fused.position) < 1e3


def test_small_preset_overfits_a_batch_of_eight() -> None:
    torch.manual_seed(0)
    pre = Preprocessor(CFG)
    sensors = ("velodyne_left", "mono_left", "radar")  # one sensor per stream: all of the network trains
    sets = [_frames(100 + i) for i in range(8)]
    batches = {s: pre.collate(s, [pre.prepare(s, fs[s]) for fs in sets]) for s in sensors}
    gen = torch.Generator().manual_seed(1)
    t_true = torch.randn(8, 3, generator=gen)
    q_true = torch.randn(8, 3, generator=gen) * 0.1
    model = UnLoc(CFG).train()
    loss_fn = PoseLoss().requires_grad_(False)  # fixed weights so the loss is a plain weighted L1 error
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    floor = float(loss_fn.s_t + loss_fn.s_r) * len(sensors)  # the loss at a perfect fit
    first = last = None
    steps = 0
    for steps in range(1, 61):  # noqa: B007
        loss = loss_fn.total(model(batches), t_true, q_true)
        opt.zero_grad()
        loss.backward()
        opt.step()
        last = float(loss.detach()) - floor
        first = last if first is None else first
        if last * 10 <= first:
            break
    assert first is not None and last is not None
    assert last * 10 <= first, f"weighted L1 error fell only from {first:.3f} to {last:.3f} in {steps} steps"
    print(f"overfit: {first:.3f} -> {last:.3f} in {steps} steps")


def test_warm_up_predicts_every_sensor_of_the_model_and_changes_no_prediction(checkpoint: Path) -> None:
    loc = Localizer.from_checkpoint(checkpoint, device="cpu")
    frames = _frames(5)
    before = loc.predict(frames, pace="radar")
    warm = loc.warm_up()
    assert sorted(warm.per_sensor) == sorted(loc.sensors) == sorted(PAPER_SENSORS)
    after = loc.predict(frames, pace="radar")
    np.testing.assert_array_equal(after.fused.position, before.fused.position)
    np.testing.assert_array_equal(after.fused.orientation_xyzw, before.fused.orientation_xyzw)
