"""The training loop: a short training lowers the validation error; seeds repeat; resume equals unbroken."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from tools.fixtures.oxford import bayer_mosaic
from tools.fixtures.sample_mcap import TINY_CONFIG, camera_rgb, landmarks, lidar_points, trajectory
from unloc_core.config import preset
from unloc_core.frames import ImageFrame, LidarFrame
from unloc_core.model import UnLoc
from unloc_core.normalize import PoseNormalizer
from unloc_core.preprocess import Preprocessor, cylinder_features, point_rows
from unloc_core.trainer import Trainer, TrainSample, TrainSettings
from unloc_stream.rig import default_sensors

SENSORS = ["velodyne_left", "mono_left"]
SENSOR_SET = default_sensors().subset(SENSORS)  # mono_left has a stream of its own, as training builds


@pytest.fixture(scope="module")
def data() -> tuple[Preprocessor, list[TrainSample], list[TrainSample]]:
    torch.set_num_threads(1)
    cfg = preset("small", **TINY_CONFIG)
    pre = Preprocessor(cfg)
    marks = landmarks()
    _, pos, yaw = trajectory(32, 0, 1)
    samples = []
    for i in range(len(pos)):
        pts = lidar_points(pos[i], float(yaw[i]), marks)
        xyzi = np.stack([pts[k] for k in ("x", "y", "z", "intensity")], axis=1)
        img = bayer_mosaic(camera_rgb(pos[i], float(yaw[i])), "rggb")
        inputs = {
            "velodyne_left": pre.prepare("velodyne_left", LidarFrame(xyzi, i)),
            "mono_left": pre.prepare("mono_left", ImageFrame(img, i, "bayer_rggb8")),
        }
        if i % 5 == 3:  # some groups lack the camera: the loss sums the sensors present
            del inputs["mono_left"]
        quat = np.array([0.0, 0.0, math.sin(yaw[i] / 2), math.cos(yaw[i] / 2)])
        samples.append(TrainSample(inputs, pos[i], quat))
    return pre, [s for i, s in enumerate(samples) if i % 4], [s for i, s in enumerate(samples) if i % 4 == 0]


def _trainer(pre: Preprocessor, train: list[TrainSample], seed: int = 0, lr: float = 1e-3) -> Trainer:
    torch.manual_seed(seed)
    norm = PoseNormalizer.fit(np.stack([s.position for s in train]))
    settings = TrainSettings(batch_size=2, lr=lr, seed=seed)
    return Trainer(UnLoc(pre.cfg, SENSOR_SET), pre, norm, SENSORS, settings)


def test_short_training_lowers_validation_error(data) -> None:
    pre, train, val = data
    trainer = _trainer(pre, train)
    before = trainer.validate(val)
    first = trainer.train_epoch(train)
    for _ in range(15):  # 16 epochs: translation falls below 0.9x for seeds 0-2 (8 was marginal)
        last = trainer.train_epoch(train)
    after = trainer.validate(val)
    assert first.samples == len(train) == 24
    assert last.loss < first.loss - 5.0
    lidar0, lidar1 = before["velodyne_left"], after["velodyne_left"]
    assert lidar1["r_mean_deg"] < 0.7 * lidar0["r_mean_deg"], (lidar0, lidar1)
    assert lidar1["t_mean_m"] < 0.9 * lidar0["t_mean_m"], (lidar0, lidar1)
    # The camera learns more slowly and less evenly: 0.71 / 0.21 / 0.74x for seeds 0-2 on an AMD EPYC host
    # (0.7 was marginal there); an untrained camera branch stays near 1.
    assert after["mono_left"]["r_mean_deg"] < 0.85 * before["mono_left"]["r_mean_deg"]
    assert after["mono_left"]["count"] == len(val) - sum(1 for s in val if "mono_left" not in s.inputs)


def test_seed_repeats_and_resume_matches_unbroken_run(data) -> None:
    pre, train, _ = data
    train = train[:8]
    a = _trainer(pre, train, seed=3)
    a.train_epoch(train)
    a.train_epoch(train)
    b = _trainer(pre, train, seed=3)
    b.train_epoch(train)
    state = b.state_dict()
    weights = {k: v.clone() for k, v in b.model.state_dict().items()}
    c = _trainer(pre, train, seed=99)  # a fresh process: other weights, restored from b
    c.model.load_state_dict(weights)
    c.load_state_dict(state)
    assert c.epoch == 1
    c.train_epoch(train)
    for (name, wa), wc in zip(a.model.state_dict().items(), c.model.state_dict().values(), strict=True):
        assert torch.equal(wa, wc), name
    assert [h.loss for h in a.history] == [h.loss for h in c.history]
    other = _trainer(pre, train, seed=4)
    other.train_epoch(train)
    assert other.history[0].loss != a.history[0].loss


def test_loss_init_and_loss_weight_lr(data) -> None:
    pre, train, _ = data
    norm = PoseNormalizer.fit(np.stack([s.position for s in train]))
    torch.manual_seed(0)
    default = Trainer(UnLoc(pre.cfg, SENSOR_SET), pre, norm, SENSORS, TrainSettings(batch_size=2))
    assert (default.loss_fn.s_t.item(), default.loss_fn.s_r.item()) == (0.0, -3.0)  # DESIGN.md
    settings = TrainSettings(batch_size=2, lr=1e-4, loss_weight_lr=0.05, loss_init=(0.5, -1.0))
    trainer = Trainer(UnLoc(pre.cfg, SENSOR_SET), pre, norm, SENSORS, settings)
    assert (trainer.loss_fn.s_t.item(), trainer.loss_fn.s_r.item()) == (0.5, -1.0)
    assert [g["lr"] for g in trainer.optimizer.param_groups] == [1e-4, 0.05]
    trainer.train_epoch(train[:2])  # one step: Adam's first step moves each weight by about its lr
    assert abs(trainer.loss_fn.s_t.item() - 0.5) == pytest.approx(0.05, rel=1e-3)
    assert abs(trainer.loss_fn.s_r.item() + 1.0) == pytest.approx(0.05, rel=1e-3)
    assert trainer.state_dict()["settings"]["loss_init"] == [0.5, -1.0]


def test_camera_jitter_changes_only_cameras_and_is_seeded(data) -> None:
    pre, train, _ = data
    trainer = _trainer(pre, train)
    rows = [0, 1, 2, 4]
    batches = trainer._batch_inputs(train, rows, min_rows=2)
    cam_batch, have = batches["mono_left"]
    cam = cam_batch.tensors["image"].clone()
    lidar = batches["velodyne_left"][0].tensors["features"].clone()
    trainer._jitter(batches, torch.Generator().manual_seed(3))
    jittered = batches["mono_left"][0].tensors["image"]
    assert torch.equal(batches["velodyne_left"][0].tensors["features"], lidar)
    for k in range(cam.shape[0]):  # per image x * gain + offset: gain in [0.75, 1.25], |offset| <= 0.25
        a, b = cam[k, 0].flatten().double(), jittered[k, 0].flatten().double()
        gain = float(((b - b.mean()) @ (a - a.mean())) / ((a - a.mean()) ** 2).sum())
        offset = float((b - gain * a).mean())
        assert 0.75 <= gain <= 1.25 and abs(offset) <= 0.25 + 1e-4
        assert not torch.allclose(a, b)
    again = trainer._batch_inputs(train, rows, min_rows=2)
    trainer._jitter(again, torch.Generator().manual_seed(3))
    assert torch.equal(again["mono_left"][0].tensors["image"], jittered)
    assert torch.equal(train[rows[have[0]]].inputs["mono_left"].tensors["image"], cam[0])  # inputs kept


def test_point_jitter_moves_lidar_points_by_sigma_and_is_seeded(data) -> None:
    pre, train, _ = data
    norm = PoseNormalizer.fit(np.stack([s.position for s in train]))
    settings = TrainSettings(batch_size=2, point_jitter_m=0.05)
    trainer = Trainer(UnLoc(pre.cfg, SENSOR_SET), pre, norm, SENSORS, settings)
    rows = [0, 1, 2, 4]
    batches = trainer._batch_inputs(train, rows, min_rows=2)
    before = {k: v.clone() for k, v in batches["velodyne_left"][0].tensors.items()}
    cam = batches["mono_left"][0].tensors["image"].clone()
    trainer._jitter_points(batches, torch.Generator().manual_seed(5))
    after = batches["velodyne_left"][0].tensors
    assert torch.equal(batches["mono_left"][0].tensors["image"], cam)  # cameras untouched
    moved = point_rows(after["features"].numpy()) - point_rows(before["features"].numpy())
    assert moved[:, :3].std() == pytest.approx(0.05, rel=0.1)
    assert np.abs(moved[:, 3]).max() == 0.0  # intensity kept
    assert torch.equal(after["coords"][:, 0], before["coords"][:, 0])  # each point stays in its sample
    feats, voxels = cylinder_features(point_rows(after["features"].numpy()), pre.cfg)
    assert np.allclose(feats, after["features"].numpy(), atol=1e-4)  # features and voxels re-partitioned
    assert np.array_equal(voxels, after["coords"][:, 1:].numpy())
    assert not torch.equal(after["coords"], before["coords"])
    again = trainer._batch_inputs(train, rows, min_rows=2)
    trainer._jitter_points(again, torch.Generator().manual_seed(5))
    assert torch.equal(again["velodyne_left"][0].tensors["features"], after["features"])
    assert torch.equal(train[0].inputs["velodyne_left"].tensors["features"],
                       before["features"][: len(train[0].inputs["velodyne_left"].tensors["features"])])
    with pytest.raises(ValueError, match="point jitter"):
        TrainSettings(point_jitter_m=-0.1)


def test_cosine_schedule_warms_up_decays_to_zero_and_resumes_exactly(data) -> None:
    settings = TrainSettings(batch_size=2, lr=1e-3, schedule="cosine", warmup_steps=4, total_steps=12)
    factors = [settings.lr_factor(k) for k in range(13)]
    assert factors[:4] == [0.25, 0.5, 0.75, 1.0]
    assert factors[4] == 1.0 and factors[8] == pytest.approx(0.5) and factors[12] == pytest.approx(0.0)
    assert all(a >= b for a, b in itertools.pairwise(factors[4:]))
    assert TrainSettings().lr_factor(1000) == 1.0  # the paper's constant rate
    with pytest.raises(ValueError, match="unknown learning-rate schedule 'linear'"):
        TrainSettings(schedule="linear")

    pre, train, _ = data
    train = train[:8]  # 4 steps per epoch

    def trainer(seed: int) -> Trainer:
        torch.manual_seed(seed)
        norm = PoseNormalizer.fit(np.stack([s.position for s in train]))
        return Trainer(UnLoc(pre.cfg, SENSOR_SET), pre, norm, SENSORS, replace(settings, seed=3))

    seen: list[float] = []
    a = trainer(3)
    for _ in range(3):
        a.train_epoch(train, lambda n, loss: seen.append(a.optimizer.param_groups[0]["lr"]))
    assert seen == pytest.approx([1e-3 * f for f in factors[:12]])
    b = trainer(3)
    b.train_epoch(train)
    state, weights = b.state_dict(), {k: v.clone() for k, v in b.model.state_dict().items()}
    c = trainer(99)
    c.model.load_state_dict(weights)
    c.load_state_dict(state)
    assert c.steps == 4
    c.train_epoch(train)
    c.train_epoch(train)
    for (name, wa), wc in zip(a.model.state_dict().items(), c.model.state_dict().values(), strict=True):
        assert torch.equal(wa, wc), name


def test_frames_of_one_sensor_each_train_in_steps_with_every_sensor(data) -> None:
    pre, train, _ = data
    frames = [TrainSample({s: x}, t.position, t.orientation) for t in train for s, x in t.inputs.items()]
    trainer = _trainer(pre, frames)
    steps = trainer.epoch_steps(frames, 0)
    lidar = [i for i, f in enumerate(frames) if "velodyne_left" in f.inputs]
    camera = [i for i, f in enumerate(frames) if "mono_left" in f.inputs]
    assert len(steps) == math.ceil(max(len(lidar), len(camera)) / 2)
    for rows in steps:  # batch_size 2 frames of every sensor in every step
        assert sorted(next(iter(frames[r].inputs)) for r in rows) == ["mono_left"] * 2 + ["velodyne_left"] * 2
    seen = [r for rows in steps for r in rows]
    assert sorted(r for r in seen if r in set(lidar)) == sorted(lidar)  # the larger sensor: each once
    assert set(seen) == set(range(len(frames)))
    assert trainer.epoch_steps(frames, 0) == steps and trainer.epoch_steps(frames, 1) != steps
    result = trainer.train_epoch(frames)
    assert result.samples == len(seen) and trainer.steps == len(steps)
