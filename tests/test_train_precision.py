"""Gradient accumulation equals the same step in one pass; bf16 and fp16 autocast train on the CPU (fp16
with a loss scale that is kept for a resumed run)."""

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
from unloc_stream.rig import default_sensors

SENSORS = ["velodyne_left", "mono_left"]


@pytest.fixture(scope="module")
def data(one_torch_thread_module: None) -> tuple[Preprocessor, list[TrainSample]]:
    pre = Preprocessor(preset("small", **TINY_CONFIG))
    marks = landmarks()
    _, pos, yaw = trajectory(12, 0, 1)
    samples = []
    for i in range(len(pos)):
        pts = lidar_points(pos[i], float(yaw[i]), marks)
        xyzi = np.stack([pts[k] for k in ("x", "y", "z", "intensity")], axis=1)
        inputs = {"velodyne_left": pre.prepare("velodyne_left", LidarFrame(xyzi, i)),
                  "mono_left": pre.prepare("mono_left", ImageFrame(
                      bayer_mosaic(camera_rgb(pos[i], float(yaw[i])), "rggb"), i, "bayer_rggb8"))}
        if i % 4 == 1:  # a group without its camera: the parts weigh each sensor by its own rows
            del inputs["mono_left"]
        quat = np.array([0, 0, math.sin(yaw[i] / 2), math.cos(yaw[i] / 2)])
        samples.append(TrainSample(inputs, pos[i], quat))
    return pre, samples


@pytest.fixture(scope="module")
def one_torch_thread_module() -> object:
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _trainer(pre: Preprocessor, samples: list[TrainSample], **settings: object) -> Trainer:
    torch.manual_seed(0)
    norm = PoseNormalizer.fit(np.stack([s.position for s in samples]))
    model = UnLoc(pre.cfg, default_sensors().subset(SENSORS))  # a stream per camera, as training builds
    return Trainer(model, pre, norm, SENSORS, TrainSettings(batch_size=6, lr=1e-3, **settings))


def _weights(trainer: Trainer) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in trainer.model.parameters()])


def test_accumulating_three_passes_is_the_step_of_one(data) -> None:
    pre, samples = data
    one = _trainer(pre, samples, frozen_batchnorm=True)
    three = _trainer(pre, samples, frozen_batchnorm=True, accumulate=3)
    start = _weights(one)
    assert three._parts(list(range(6))) == [[0, 1], [2, 3], [4, 5]]
    torch.manual_seed(1)  # slot attention's initial slots: the same draws, in the same order
    a = one.train_epoch(samples)
    torch.manual_seed(1)
    b = three.train_epoch(samples)
    assert b.loss == pytest.approx(a.loss, rel=1e-6)
    moved = (_weights(one) - start).abs()
    diff = (_weights(one) - _weights(three)).abs()
    # The gradients agree to float32 rounding. Adam scales each element by its own RMS, so elements
    # whose gradient is at rounding level (slot attention's q and k, ~1e-8 at the start) may step
    # another way, by at most 2 lr per step (2 steps); every other weight agrees far closer.
    assert float(diff.max()) <= 2 * 1e-3 * 2
    trained = moved > 1e-4
    assert int(trained.sum()) > 10_000
    assert float((diff[trained] <= 1e-2 * moved[trained]).float().mean()) > 0.99
    # With batch statistics (not frozen) each pass normalises over its own two samples: another step.
    local = _trainer(pre, samples, accumulate=3)
    torch.manual_seed(1)
    local.train_epoch(samples)
    assert float((_weights(local) - _weights(one)).abs().max()) > 1e-4


@pytest.mark.parametrize("precision", ["bf16", "fp16"])
def test_autocast_trains_near_fp32_and_keeps_its_scale(data, precision: str) -> None:
    pre, samples = data
    ref = _trainer(pre, samples)
    low = _trainer(pre, samples, precision=precision)
    torch.manual_seed(2)
    ref_loss = ref.train_epoch(samples).loss
    torch.manual_seed(2)
    low_loss = low.train_epoch(samples).loss
    assert math.isfinite(low_loss) and low_loss != ref_loss
    state = low.state_dict()
    if precision == "bf16":
        assert low_loss == pytest.approx(ref_loss, rel=0.05)
        assert state["grad_scaler"] == {}
        return
    # fp16: the scale starts at 2^16 and halves on every step whose gradients overflow (skipped).
    assert 0 < state["grad_scaler"]["scale"] <= 65536.0
    again = _trainer(pre, samples, precision="fp16")
    again.load_state_dict(state)
    assert again.precision.scaler.get_scale() == state["grad_scaler"]["scale"]
