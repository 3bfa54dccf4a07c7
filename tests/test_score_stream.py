"""Sample streaming: groups come out before the file is read to the end; missing frames are named."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from tools.fixtures.sample_mcap import TINY_CONFIG, lidar_points, write_drive
from unloc_core.config import preset
from unloc_stream.batch import samples as samples_mod
from unloc_stream.errors import UnlocError
from unloc_stream.mcap import foxglove_msgs as fm
from unloc_stream.mcap.reader import McapReader
from unloc_stream.mcap.writer import McapWriter


def test_groups_stream_in_order_before_the_end(tmp_path: Path, monkeypatch) -> None:
    path = write_drive(tmp_path / "d.mcap", n_samples=12, sensors=("velodyne_left", "mono_left"))
    groups = samples_mod.read_samples(path)
    consumed = []
    real = McapReader.messages

    def counting(self, *args, **kwargs):
        for msg in real(self, *args, **kwargs):
            consumed.append(msg.topic)
            yield msg

    monkeypatch.setattr(McapReader, "messages", counting)
    stream = samples_mod.iter_sample_inputs(path, groups, ["velodyne_left", "mono_left"])
    first, inputs = next(stream)
    assert first.index == 0 and set(inputs) == {"velodyne_left", "mono_left"}
    assert len(consumed) == 2  # the two frames of group 0, nothing more
    rest = list(stream)
    assert [g.index for g, _ in rest] == list(range(1, 12))
    assert len(consumed) == 24
    lidar = rest[4][1]["velodyne_left"]
    assert lidar.timestamp_ns == rest[4][0].frames["velodyne_left"].timestamp_ns
    assert lidar.points.shape[1] == 4 and np.isfinite(lidar.points).all()


def _one_frame_file(path: Path) -> Path:
    """Two samples, the second referencing a LiDAR frame the file lacks."""
    pts = lidar_points(np.zeros(3), 0.0, np.array([[5.0, 0.0, 0.0]]))
    pose = {
        "position": {"x": 0.0, "y": 0.0, "z": 0.0},
        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
    }
    with McapWriter(path) as w:
        for i, t in enumerate((1000, 2000)):
            if i == 0:
                w.write("/velodyne_left", fm.POINT_CLOUD, fm.point_cloud(pts, t, "velodyne_left"), t)
            w.write(
                "/unloc/samples",
                "unloc.Sample",
                {
                    "index": i,
                    "timestamp_ns": t,
                    "anchor": "velodyne_left",
                    "frame_id": "world",
                    "pose": pose,
                    "source": "poses",
                    "frames": {"velodyne_left": {"topic": "/velodyne_left", "timestamp_ns": t}},
                },
                t,
            )
    return path


def test_missing_frame_is_named(tmp_path: Path) -> None:
    path = _one_frame_file(tmp_path / "m.mcap")
    groups = samples_mod.read_samples(path)
    stream = samples_mod.iter_sample_inputs(path, groups, ["velodyne_left"])
    assert next(stream)[0].index == 0
    with pytest.raises(UnlocError, match=r"m\.mcap: a sample references /velodyne_left at log time 2000"):
        next(stream)


def test_feeder_process_gives_what_decoding_here_gives_and_its_errors(tmp_path: Path) -> None:
    factory = samples_mod.PrepareFactory(preset("small", **TINY_CONFIG).to_dict())
    sensors = ["velodyne_left", "mono_left", "radar"]
    path = write_drive(tmp_path / "d.mcap", n_samples=10, sensors=tuple(sensors))
    groups = samples_mod.read_samples(path)
    here = list(samples_mod.iter_sample_inputs(path, groups, sensors, factory))
    for workers in (1, 2):  # the feeder decoding itself, and handing decoding on to one more process
        feeder = samples_mod.SampleFeeder(path, groups, sensors, factory, workers=workers)
        try:
            there = list(feeder)
        finally:
            feeder.close()
        assert [g.index for g, _ in there] == [g.index for g, _ in here] == list(range(10))
        for (_, a), (_, b) in zip(here, there, strict=True):
            assert set(a) == set(b) == set(sensors)
            for s in sensors:
                assert a[s].timestamp_ns == b[s].timestamp_ns
                for k, v in a[s].tensors.items():
                    assert torch.equal(v, b[s].tensors[k]), (s, k)
    bad = _one_frame_file(tmp_path / "m.mcap")
    feeder = samples_mod.SampleFeeder(bad, samples_mod.read_samples(bad), ["velodyne_left"], factory)
    try:
        it = iter(feeder)
        assert next(it)[0].index == 0
        with pytest.raises(UnlocError, match=r"m\.mcap: a sample references /velodyne_left at log time 2000"):
            next(it)
    finally:
        feeder.close()
    feeder = samples_mod.SampleFeeder(path, groups, sensors, factory)
    feeder.close()  # while it is still working: its process stops
    assert not feeder._proc.is_alive()
