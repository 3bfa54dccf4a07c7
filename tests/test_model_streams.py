"""Stream shapes of the paper preset, slot attention order invariance, loss minimum, ResNet weight names."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from unloc_core.config import PAPER, ModelConfig, preset
from unloc_core.frames import ImageFrame, LidarFrame
from unloc_core.image_stream import ImageStream
from unloc_core.lidar_stream import LidarStream
from unloc_core.loss import PoseLoss, logq_to_quat_torch, quat_to_logq_torch
from unloc_core.model import UnLoc
from unloc_core.preprocess import Preprocessor
from unloc_core.resnet import ResNetPrefix
from unloc_core.sensors import Modality
from unloc_core.slot_attention import SlotAttention
from unloc_stream.rig import default_sensors, paper_sensors

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_paper_lidar_encoder_shape() -> None:
    torch.manual_seed(0)
    assert PAPER.grid_size == (480, 360, 32)
    assert PAPER.lidar_out_shape == (30, 23, 8)
    rng = np.random.default_rng(0)
    n = 60  # few points: the cost of the 512-channel blocks grows with the active voxels
    pts = np.c_[rng.uniform(-45, 45, (n, 2)), rng.uniform(-3.5, 1.5, n), rng.uniform(0, 1, n)]
    pre = Preprocessor(PAPER)
    frames = [LidarFrame(pts.astype(np.float32), 1), LidarFrame(pts[::2].astype(np.float32), 2)]
    batch = pre.collate("velodyne_left", [pre.prepare("velodyne_left", f) for f in frames])
    stream = LidarStream(PAPER).eval()
    with torch.no_grad():
        enc = stream.encode(batch.tensors["features"], batch.tensors["coords"], 2)
        feat = stream(batch.tensors["features"], batch.tensors["coords"], 2)
    assert tuple(enc.spatial_shape) == (30, 23, 8)
    assert enc.features.shape[1] == 512
    assert set(enc.indices[:, 0].tolist()) == {0, 1}
    assert feat.shape == (2, 1024)


def test_paper_image_streams_give_d_1024() -> None:
    torch.manual_seed(0)
    cam = ImageStream(PAPER, 3, 512).eval()
    assert cam.pos_enc.pe.shape == (1, 512, 16, 16)  # H/32 x W/32 tokens: HW/1024 = 256
    with torch.no_grad():
        x = torch.randn(1, 3, 512, 512)
        fmap = cam.resnet(x)
        assert fmap.shape == (1, 512, 64, 64)  # ResNet-152 prefix: 512 x H/8 x W/8
        tokens = cam.linear(cam.pos_enc(cam.finetune(fmap)).flatten(2).transpose(1, 2))
        assert tokens.shape == (1, 256, 1024)
        out = cam.head(cam.slots(tokens))
    assert out.shape == (1, 1024)
    assert cam.slots.num_slots == 20 and cam.slots.iters == 3
    # the radar stream: the same architecture after a 3x3 conv from 1 to 3 channels (small input here)
    cfg = PAPER.with_(name="paper-64", radar_size=64)
    radar = ImageStream(cfg, 1, 64).eval()
    assert radar.radar_conv.in_channels == 1 and radar.radar_conv.out_channels == 3
    with torch.no_grad():
        assert radar(torch.randn(2, 1, 64, 64)).shape == (2, 1024)
    with pytest.raises(ValueError, match="expects"):
        radar(torch.randn(2, 3, 64, 64))


def test_slot_attention_is_invariant_to_input_order() -> None:
    torch.manual_seed(1)
    sa = SlotAttention(32, 5, iters=3).eval()
    x = torch.randn(2, 40, 32)
    perm = torch.randperm(40)
    with torch.no_grad():
        a = sa(x)
        b = sa(x[:, perm])
        c = sa(x[:, :20])
    assert a.shape == (2, 5, 32)
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    assert (a - c).abs().max() > 1e-3  # it does depend on the inputs themselves
    sa.train()
    slots = sa.initial_slots(2)
    torch.testing.assert_close(sa(x, slots=slots), sa(x[:, perm], slots=slots), rtol=1e-5, atol=1e-5)


def test_slots_compete_in_eval_mode_too() -> None:
    """Eval starts from one fixed noise draw: deterministic, the same in every instance, and the slots
    differ, so the attention is not the uniform mean that K copies of μ would give."""
    torch.manual_seed(3)
    sa = SlotAttention(32, 5, iters=3).eval()
    x = torch.randn(2, 40, 32)
    with torch.no_grad():
        a, b = sa(x), sa(x)
        start = sa.initial_slots(2)
        uniform = sa(x, slots=sa.slots_mu.expand(2, 5, -1))
        twin = SlotAttention(32, 5, iters=3)
        twin.load_state_dict(sa.state_dict())
        c = twin.eval()(x)
        alone = sa(x[:1])
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(a, c)
    torch.testing.assert_close(alone, a[:1], rtol=1e-5, atol=1e-5)
    assert (start[0, 1:] - start[0, :1]).abs().max() > 1e-2  # the K starting slots differ
    assert (a[0, 1:] - a[0, :1]).abs().max() > 1e-2  # and so do the slots they end as
    assert (uniform[0, 1:] - uniform[0, :1]).abs().max() < 1e-5  # K copies of mu never separate
    assert (a - uniform).abs().max() > 1e-2
    assert "eval_noise" not in sa.state_dict()  # checkpoints stay as they were


def test_loss_is_minimal_at_the_truth() -> None:
    torch.manual_seed(2)
    loss = PoseLoss()
    assert float(loss.s_t.detach()) == 0.0 and float(loss.s_r.detach()) == -3.0
    t = torch.randn(6, 3)
    q = torch.randn(6, 3) * 0.2
    with torch.no_grad():
        at_truth = float(loss(t, q, t, q))
        assert at_truth == pytest.approx(-3.0)
        for _ in range(20):
            dt, dq = torch.randn(6, 3) * 0.1, torch.randn(6, 3) * 0.01
            assert float(loss(t + dt, q, t, q)) > at_truth
            assert float(loss(t, q + dq, t, q)) > at_truth
        # the rotation term weighs exp(3) ~ 20x: 0.01 in log-q costs as much as 0.2 in translation
        assert float(loss(t, q + 0.01, t, q)) - at_truth == pytest.approx(0.01 * np.exp(3.0), rel=1e-4)
        # summed over sensors
        total = loss.total({"velodyne_left": (t, q), "radar": (t + 1, q)}, t, q)
        assert float(total) == pytest.approx(-3.0 + (1.0 - 3.0))
    # with learned weights the loss still has a minimum: d/ds_t = 1 - exp(-s_t)|e| = 0 at s_t = log|e|
    err = torch.full((4, 3), 0.5)
    s_t = torch.tensor(0.0, requires_grad=True)
    opt = torch.optim.SGD([s_t], lr=0.1)
    for _ in range(300):
        opt.zero_grad()
        v = torch.exp(-s_t) * err.abs().mean() + s_t
        v.backward()
        opt.step()
    assert float(s_t.detach()) == pytest.approx(np.log(0.5), abs=1e-3)


def test_torch_log_quaternion_round_trip_and_hemisphere() -> None:
    q = torch.nn.functional.normalize(torch.randn(100, 4, dtype=torch.float64), dim=1)
    lq = quat_to_logq_torch(q)
    back = logq_to_quat_torch(lq)
    canon = torch.where(q[:, 3:4] < 0, -q, q)
    torch.testing.assert_close(back, canon)
    torch.testing.assert_close(quat_to_logq_torch(-q), lq)


def test_small_preset_is_a_smaller_config_of_the_same_model() -> None:
    small = preset("small")
    assert small.feature_dim < PAPER.feature_dim and small.image_size < PAPER.image_size
    assert small.num_slots <= 20
    custom = preset("small", image_size=64, name="tiny")
    assert custom.image_size == 64 and custom.name == "tiny"
    assert ModelConfig.from_dict(custom.to_dict()) == custom
    with pytest.raises(ValueError, match="unknown model preset"):
        preset("huge")
    with pytest.raises(ValueError, match="unknown fields"):
        ModelConfig.from_dict({**small.to_dict(), "bogus": 1})


def test_cameras_with_own_streams_go_through_them_and_the_others_share_one() -> None:
    cfg = preset("small", image_size=32, camera_streams=("mono_left", "mono_rear"))
    assert ModelConfig.from_dict(cfg.to_dict()).camera_streams == ("mono_left", "mono_rear")
    assert PAPER.camera_streams == ()  # the paper: one stream for every camera
    torch.manual_seed(0)
    model = UnLoc(cfg).eval()
    assert sorted(model.cameras) == ["mono_left", "mono_rear"]
    assert model.image_stream("mono_left", Modality.CAMERA) is model.cameras["mono_left"]
    assert model.image_stream("mono_right", Modality.CAMERA) is model.camera
    assert model.image_stream("radar", Modality.RADAR) is model.radar
    pre = Preprocessor(cfg)
    img = np.random.default_rng(0).integers(0, 256, (32, 32), dtype=np.uint8)
    batches = {s: pre.collate(s, [pre.prepare(s, ImageFrame(img, 0, "bayer_rggb8"))])
               for s in ("mono_left", "mono_right", "mono_rear", "stereo_left")}
    with torch.no_grad():
        before = model(batches)
        assert not torch.allclose(before["mono_left"][0], before["mono_rear"][0])  # same image, own streams
        torch.testing.assert_close(before["mono_right"][0], before["stereo_left"][0])  # both shared
        model.cameras["mono_left"].head.norm.bias.add_(1.0)
        after = model(batches)
    assert not torch.allclose(after["mono_left"][0], before["mono_left"][0])
    for s in ("mono_right", "mono_rear", "stereo_left"):
        torch.testing.assert_close(after[s][0], before[s][0])
    with pytest.raises(ValueError, match="camera_streams names 'radar', not a camera"):
        UnLoc(preset("small", camera_streams=("radar",)), default_sensors())


def test_resnet_weights_load_by_torchvision_names(tmp_path: Path) -> None:
    cfg = preset("small")
    torch.manual_seed(3)
    src = UnLoc(cfg)
    state = src.camera.resnet.state_dict()
    # torchvision's names: conv1.weight, bn1.*, layer1.0.conv1.weight, layer1.0.downsample.0.weight, ...
    assert "conv1.weight" in state and "bn1.running_mean" in state
    assert "layer1.0.downsample.0.weight" in state and "layer2.1.conv3.weight" in state
    full = dict(state)
    full["fc.weight"] = torch.zeros(10, 4)  # a whole-network file has more; those entries are ignored
    full["layer3.0.conv1.weight"] = torch.zeros(1)
    path = tmp_path / "resnet152.pth"
    torch.save(full, path)
    dst = UnLoc(cfg, default_sensors().subset(paper_sensors()))
    assert not torch.equal(dst.camera.resnet.conv1.weight, src.camera.resnet.conv1.weight)
    n = dst.load_resnet_weights(path)
    streams = [*dst.camera_stream_modules(), dst.radar]  # small: shared, mono_left/right/rear, radar
    assert len(streams) == 5 and n == len(streams) * len(state)
    for stream in streams:
        torch.testing.assert_close(stream.resnet.layer2[0].downsample[0].weight,
                                   src.camera.resnet.layer2[0].downsample[0].weight)
    del full["layer1.0.conv2.weight"]
    torch.save(full, path)
    with pytest.raises(ValueError, match=r"lack 'layer1\.0\.conv2\.weight'"):
        UnLoc(cfg).load_resnet_weights(path)
    paper_resnet = ResNetPrefix(PAPER.resnet_width, PAPER.resnet_layers).state_dict()
    torch.save(paper_resnet, path)
    with pytest.raises(ValueError, match="has shape"):
        UnLoc(cfg).load_resnet_weights(path)


def test_gradients_reach_every_group_of_the_lidar_stream() -> None:
    torch.manual_seed(0)
    cfg = preset("small")
    rng = np.random.default_rng(0)
    pre = Preprocessor(cfg)
    scans = [np.column_stack([rng.uniform(-30, 30, (6000, 2)), rng.uniform(-2, 4, 6000),
                              rng.uniform(0, 1, 6000)]).astype(np.float32) for _ in range(4)]
    batch = pre.collate("L1", [pre.prepare("L1", LidarFrame(s, 0)) for s in scans], torch.Generator())
    model = UnLoc(cfg).train()
    t, q = model({"velodyne_left": batch})["velodyne_left"]
    (t.square().sum() + q.square().sum()).backward()
    groups: dict[str, float] = {}
    for name, p in model.lidar.named_parameters():
        group = name.split(".")[0] + ("." + name.split(".")[1] if name.startswith("cbd") else "")
        groups[group] = groups.get(group, 0.0) + float(p.grad.abs().sum()) if p.grad is not None else 0.0
    assert set(groups) >= {"point_mlp", "cb", "cbd.0", "cbd.1", "cbd.2", "cbd.3"}
    assert all(v > 0 for v in groups.values()), groups
