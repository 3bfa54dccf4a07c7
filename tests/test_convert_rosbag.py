"""`unloc convert rosbag`: ROS 2 and ROS 1 bags (written with rosbags) become the same file as their
source: frames byte for byte, the ground truth at every frame, the samples."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
from live_helpers import GT_TOPIC, write_drive

from unloc_stream.cli import main
from unloc_stream.mcap_decode import decode
from unloc_stream.mcap_reader import McapReader

BIN = Path(__file__).resolve().parents[1] / ".venv" / "bin"
MAP = f"velodyne_left=/velodyne_left,L2=/velodyne_right,mono_left=/mono_left,poses={GT_TOPIC}"


def _tool(name: str) -> str:
    return str(BIN / name) if (BIN / name).exists() else name


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """A drive, its ROS 2 export and that bag converted to ROS 1."""
    tmp = tmp_path_factory.mktemp("rosbag")
    src, ros2, ros1 = tmp / "drive.mcap", tmp / "drive_ros2", tmp / "drive.bag"
    write_drive(src, seconds=1.0)
    assert main(["export", "ros2", str(src), "-o", str(ros2), "--quiet"]) == 0
    conv = subprocess.run([_tool("rosbags-convert"), "--src", str(ros2), "--dst", str(ros1)],
                          capture_output=True, text=True, timeout=60)
    assert conv.returncode == 0, conv.stderr
    return src, ros2, ros1


def _by_topic(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with McapReader(path) as r:
        for m in r.messages():
            out.setdefault(m.topic, []).append(m)
    return out


@pytest.mark.parametrize("which", ["ros2", "ros1"])
def test_a_bag_converts_to_the_file_it_came_from(bags, tmp_path: Path, which: str) -> None:
    src, ros2, ros1 = bags
    out = tmp_path / "again.mcap"
    bag = ros2 if which == "ros2" else ros1
    assert main(["convert", "rosbag", str(bag), "-o", str(out), "--map", MAP, "--quiet"]) == 0
    before, after = _by_topic(src), _by_topic(out)
    for topic in ("/velodyne_left", "/velodyne_right", "/mono_left"):
        assert [m.log_time_ns for m in after[topic]] == [m.log_time_ns for m in before[topic]], topic
        for a, b in zip(after[topic], before[topic], strict=True):
            da, db = decode(a), decode(b)
            if topic == "/mono_left":
                assert da.encoding == db.encoding == "bayer_rggb8" and np.array_equal(da.image, db.image)
            else:
                assert da.points.dtype.names == db.points.dtype.names
                assert np.array_equal(da.points, db.points)
    truth = {m.log_time_ns: decode(m).position for m in before[GT_TOPIC]}
    for m in after[GT_TOPIC]:
        assert np.allclose(decode(m).position, truth[m.log_time_ns])
    assert len(after["/unloc/samples"]) >= 10
    with McapReader(out) as r:
        tf = {decode(m).child_frame_id: decode(m) for m in r.messages(topics=["/tf_static"])}
        meta = {m.name: m.data for m in r.metadata()}
    assert sorted(tf) == ["mono_left", "velodyne_left", "velodyne_right"]
    assert tf["mono_left"].parent_frame_id == "vehicle"
    assert np.allclose(tf["mono_left"].translation, [1, 0, -1.5])
    assert meta["dataset"]["name"] == "rosbag" and "poses=" in meta["dataset"]["topics"]


def test_bad_maps_and_bags_are_one_line(bags, tmp_path: Path, capsys) -> None:
    _src, ros2, _ros1 = bags
    out = tmp_path / "x.mcap"
    cases = [
        (["--map", "velodyne_left=/nope"], "no such topic in the bag"),
        (["--map", "mono_left=/velodyne_left"], "sensor_msgs/msg/PointCloud2 is not a mono_left type"),
        (["--map", "poses=/mono_left,velodyne_left=/velodyne_left"], "is not a poses type"),
        (["--map", "L9=/velodyne_left"], "--map 'L9=/velodyne_left'"),
        ([], "--map: a bag needs its topics named"),
    ]
    for extra, message in cases:
        assert main(["convert", "rosbag", str(ros2), "-o", str(out), "--quiet", *extra]) != 0
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], (extra, err)
        assert not out.exists()
    not_a_bag = tmp_path / "junk.bag"
    not_a_bag.write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 64)
    assert main(["convert", "rosbag", str(not_a_bag), "-o", str(out), "--quiet", "--map", MAP]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a readable ROS bag" in err[0], err
