"""The training loop: a short training lowers the validation error; seeds repeat; resume equals unbroken."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tools.fixtures.oxford import bayer_mosaic
from tools.fixtures.sample_mcap import TINY_CONFIG, camera_rgb, landmarks, lidar_points, trajectory
from unloc_core.config import preset
from unloc_core.frames import ImageFrame, LidarFrame
from unloc_core.model import UnLoc
from unloc_core.normalize import PoseNormalizer
from unloc_core.preprocess import Preprocessor
from unloc_core.trainer import Trainer, TrainSample, TrainSettings

SENSORS = ["velodyne_left", "mono_left"]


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
    return Trainer(UnLoc(pre.cfg), pre, norm, SENSORS, TrainSettings(batch_size=2, lr=lr, seed=seed))


def test_short_training_lowers_validation_error(data) -> None:
    pre, train, val = data
    trainer = _trainer(pre, train)
    before = trainer.validate(val)
    first = trainer.train_epoch(train)
    for _ in range(7):
        last = trainer.train_epoch(train)
    after = trainer.validate(val)
    assert first.samples == len(train) == 24
    assert last.loss < first.loss - 5.0
    lidar0, lidar1 = before["velodyne_left"], after["velodyne_left"]
    assert lidar1["r_mean_deg"] < 0.7 * lidar0["r_mean_deg"], (lidar0, lidar1)
    assert lidar1["t_mean_m"] < 0.9 * lidar0["t_mean_m"], (lidar0, lidar1)
    assert after["mono_left"]["r_mean_deg"] < 0.7 * before["mono_left"]["r_mean_deg"]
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
