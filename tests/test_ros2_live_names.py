"""The rmw_zenoh names and bytes of `unloc localize --ros2`, and its bad arguments."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest

from unloc_stream.cli.main import main
from unloc_stream.errors import ConfigError
from unloc_stream.live.replay import ReplaySettings
from unloc_stream.live.ros2_live import (
    attachment,
    data_key,
    dds_type_name,
    mangle,
    parse_attachment,
    ros_node_name,
)
from unloc_stream.live.worker_settings import WorkerSettings


def test_names_follow_rmw_zenoh() -> None:
    assert dds_type_name("geometry_msgs/msg/PoseWithCovarianceStamped") == (
        "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_")
    assert mangle("/unloc/pose") == "%unloc%pose" and mangle("") == "%"
    assert data_key(3, "/a/b", "std_msgs/msg/String").startswith("3/a/b/std_msgs::msg::dds_::String_/RIHS01_")
    assert ros_node_name("w-1") == "unloc_w_1" and ros_node_name("unloc_x") == "unloc_x"


def test_the_attachment_is_two_int64_and_a_16_byte_gid() -> None:
    gid = bytes(range(16))
    data = attachment(42, 1_547_131_046_000_000_000, gid)
    assert data == struct.pack("<qqB", 42, 1_547_131_046_000_000_000, 16) + gid
    assert parse_attachment(data) == (42, 1_547_131_046_000_000_000, gid)
    with pytest.raises(ValueError, match="16 bytes"):
        attachment(1, 1, b"short")
    with pytest.raises(ValueError, match="rmw_zenoh attachment"):
        parse_attachment(b"\x01\x02")


@pytest.mark.parametrize(("argv", "env", "message"), [
    (["--domain", "3"], None, "--domain: only with --ros2"),
    (["--ros2", "--domain", "300"], None, "--domain '300': a ROS domain id is 0..232"),
    (["--ros2"], "x7", "ROS_DOMAIN_ID 'x7': not a number"),
])
def test_bad_ros2_arguments_are_one_line(tmp_path: Path, monkeypatch, capsys, argv, env, message) -> None:
    ckpt = tmp_path / "m.pt"
    ckpt.write_bytes(b"not read: the arguments are checked first")
    if env is not None:
        monkeypatch.setenv("ROS_DOMAIN_ID", env)
    assert main(["localize", "--model", str(ckpt), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_ros2_settings_resolve_the_domain_once_and_travel_as_json(tmp_path: Path, monkeypatch) -> None:
    """The domain is resolved when the settings are made ($ROS_DOMAIN_ID), so a child process given them
    as JSON (`unloc pipeline`) publishes in the parent's domain, whatever its own environment says."""
    monkeypatch.setenv("ROS_DOMAIN_ID", "7")
    worker = WorkerSettings(model=tmp_path / "m.pt", ros2=True, ros2_topic="/car1/pose")
    assert worker.domain == worker.ros2_domain == 7
    replay = ReplaySettings(file=tmp_path / "d.mcap", ros2=True, domain=3)
    (tmp_path / "w.json").write_text(worker.to_json())
    (tmp_path / "r.json").write_text(replay.to_json())
    monkeypatch.setenv("ROS_DOMAIN_ID", "9")
    assert WorkerSettings.from_json(tmp_path / "w.json") == worker
    assert ReplaySettings.from_json(tmp_path / "r.json").ros2_domain == 3
    assert WorkerSettings(model=tmp_path / "m.pt").ros2_domain is None
    with pytest.raises(ConfigError, match="--domain: only with --ros2"):
        ReplaySettings(file=tmp_path / "d.mcap", domain=3)
    with pytest.raises(ConfigError, match="--ros2-topic '/a b': not a ROS topic name"):
        WorkerSettings(model=tmp_path / "m.pt", ros2=True, ros2_topic="/a b")
