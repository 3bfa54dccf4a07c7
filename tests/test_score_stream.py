"""Sample streaming: groups come out before the file is read to the end; missing frames are named."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tools.fixtures.sample_mcap import lidar_points, write_drive
from unloc_stream import foxglove_msgs as fm
from unloc_stream import samples as samples_mod
from unloc_stream.errors import UnlocError
from unloc_stream.mcap_reader import McapReader
from unloc_stream.mcap_writer import McapWriter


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


def test_missing_frame_is_named(tmp_path: Path) -> None:
    path = tmp_path / "m.mcap"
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
    groups = samples_mod.read_samples(path)
    stream = samples_mod.iter_sample_inputs(path, groups, ["velodyne_left"])
    assert next(stream)[0].index == 0
    with pytest.raises(UnlocError, match=r"m\.mcap: a sample references /velodyne_left at log time 2000"):
        next(stream)
