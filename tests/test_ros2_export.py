"""`unloc export ros2`: a rosbag2 folder that rosbags reads back with the source's values, and that
rosbags-convert and pymcap-cli accept."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from live_helpers import GT_TOPIC, T0, write_drive
from ros_tools import to_ros1, tool

from unloc_stream.cli.main import main
from unloc_stream.mcap import foxglove_msgs as fm
from unloc_stream.mcap.decode import decode
from unloc_stream.mcap.reader import McapReader
from unloc_stream.mcap.writer import McapWriter

ESTIMATE = {
    "timestamp_ns": T0 + 50_000_000,
    "frame_id": "world",
    "combination": "L1+C1",
    "pose": {
        "position": {"x": 10.5, "y": -2.25, "z": 0.5},
        "orientation": {"x": 0, "y": 0, "z": 0.6, "w": 0.8},
    },
    "sensors": [{"sensor": "velodyne_left", "timestamp_ns": T0}],
    "model_id": "sha256:ab",
    "latency_ms": 3.0,
}


def _source(path: Path) -> None:
    """write_drive's sensors and ground truth, and every other kind of message the project writes."""
    write_drive(path, seconds=0.5)
    extra = path.with_name("extra.mcap")
    with McapWriter(extra) as w:
        w.write(
            "/radar",
            "foxglove.CompressedImage",
            fm.compressed_image(b"\x89PNG-bytes", "png", T0, "radar"),
            T0,
        )
        w.write(
            "/gps/fix",
            "foxglove.LocationFix",
            fm.location_fix(T0, "gps", 51.75, -1.25, 110.0, np.eye(3).ravel() * 2.0, 2),
            T0,
        )
        cal = fm.message_class("foxglove.CameraCalibration")(
            frame_id="mono_left_optical",
            width=32,
            height=24,
            distortion_model="plumb_bob",
            D=[0.1, 0, 0, 0, 0],
            K=[400, 0, 16, 0, 400, 12, 0, 0, 1],
            P=[400, 0, 16, 0, 0, 400, 12, 0, 0, 0, 1, 0],
        )
        cal.timestamp.FromNanoseconds(T0)
        w.write("/mono_left/camera_info", "foxglove.CameraCalibration", cal, T0)
        w.write("/unloc/estimate/L1+C1", "unloc.PoseEstimate", ESTIMATE, ESTIMATE["timestamp_ns"])
        w.write(
            "/unloc/pose/L1+C1",
            "foxglove.PoseInFrame",
            fm.pose_in_frame(ESTIMATE["timestamp_ns"], "world", (10.5, -2.25, 0.5), (0, 0, 0.6, 0.8)),
            ESTIMATE["timestamp_ns"],
        )
        w.write(
            "/tf",
            "foxglove.FrameTransform",
            fm.frame_transform(T0, "map", "base_link", (1, 2, 3), (0, 0, 0, 1)),
            T0,
        )
    merged = path.with_name("merged.mcap")
    with McapWriter(merged) as w, McapReader(path) as a, McapReader(extra) as b:
        for r in (a, b):
            infos = r.topics()
            for m in r.messages():
                i = infos[m.topic]
                w.write_raw(
                    m.topic,
                    i.schema_name,
                    i.message_encoding,
                    i.schema_encoding,
                    i.schema_data,
                    m.data,
                    m.log_time_ns,
                    m.publish_time_ns,
                    m.sequence,
                )
    merged.replace(path)


def _bag(path: Path) -> dict[str, list[tuple[int, object]]]:
    from rosbags.highlevel import AnyReader

    out: dict[str, list[tuple[int, object]]] = {}
    with AnyReader([path]) as reader:
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic, []).append((t, reader.deserialize(raw, conn.msgtype)))
    return out


def _ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def test_export_reads_back_with_the_source_values(tmp_path: Path, capsys) -> None:
    src, out = tmp_path / "drive.mcap", tmp_path / "drive_ros2"
    _source(src)
    assert main(["export", "ros2", str(src), "-o", str(out), "--quiet"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["drive_ros2.mcap", "metadata.yaml"]
    bag = _bag(out)
    with McapReader(src) as r:
        source: dict[str, list] = {}
        for m in r.messages():
            source.setdefault(m.topic, []).append(m)
    assert "/unloc/pose/L1_C1" not in bag and "/unloc/estimate/L1_C1" in bag
    for topic in ("/velodyne_left", "/velodyne_right"):
        assert [t for t, _ in bag[topic]] == [m.log_time_ns for m in source[topic]]
        for (_t, pc2), m in zip(bag[topic], source[topic], strict=True):
            cloud = decode(m)
            pb = fm.message_class("foxglove.PointCloud")()
            pb.ParseFromString(m.data)
            assert bytes(pc2.data) == pb.data and pc2.point_step == pb.point_stride
            assert pc2.width == len(cloud.points) and _ns(pc2.header.stamp) == cloud.timestamp_ns
            assert [(f.name, f.offset, f.datatype) for f in pc2.fields][:4] == [
                ("x", 0, 7),
                ("y", 4, 7),
                ("z", 8, 7),
                ("intensity", 12, 7),
            ]
    ((_, img),) = bag["/mono_left"][:1]
    first = decode(source["/mono_left"][0])
    assert img.encoding == "bayer_rggb8" and (img.height, img.width) == first.image.shape
    assert np.array_equal(np.asarray(img.data).reshape(first.image.shape), first.image)
    assert bytes(bag["/radar"][0][1].data) == b"\x89PNG-bytes" and bag["/radar"][0][1].format == "png"
    fix = bag["/gps/fix"][0][1]
    assert (fix.latitude, fix.longitude, fix.altitude, fix.position_covariance_type) == (
        51.75,
        -1.25,
        110.0,
        2,
    )
    assert list(fix.position_covariance) == list(np.eye(3).ravel() * 2.0)
    info = bag["/mono_left/camera_info"][0][1]
    assert list(info.k) == [400, 0, 16, 0, 400, 12, 0, 0, 1] and info.distortion_model == "plumb_bob"
    assert (info.width, info.height, info.header.frame_id) == (32, 24, "mono_left_optical")
    ((t_static, tf_static),) = bag["/tf_static"]
    assert t_static == T0 and sorted(t.child_frame_id for t in tf_static.transforms) == [
        "mono_left",
        "velodyne_left",
        "velodyne_right",
    ]
    assert {t.header.frame_id for t in tf_static.transforms} == {"base_link"}
    tf = bag["/tf"][0][1].transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id, tf.transform.translation.z) == ("map", "base_link", 3.0)
    for (t, odom), m in zip(bag[GT_TOPIC], source[GT_TOPIC], strict=True):
        gt = decode(m)
        p = odom.pose.pose.position
        assert t == m.log_time_ns and np.allclose([p.x, p.y, p.z], gt.position)
        assert odom.header.frame_id == "map" and odom.child_frame_id == "base_link"
    ((t_est, est),) = bag["/unloc/estimate/L1_C1"]
    assert t_est == ESTIMATE["timestamp_ns"] and _ns(est.header.stamp) == ESTIMATE["timestamp_ns"]
    q = est.pose.pose.orientation
    assert (est.pose.pose.position.x, q.z, q.w, est.header.frame_id) == (10.5, 0.6, 0.8, "world")
    metadata = (out / "metadata.yaml").read_text()
    assert metadata.count("durability: transient_local") == 1 and "storage_identifier: mcap" in metadata
    from rosbags.rosbag2 import Reader

    with Reader(out) as reader:
        qos = {c.topic: c.ext.offered_qos_profiles[0].durability.name for c in reader.connections}
        assert qos["/tf_static"] == "TRANSIENT_LOCAL" and qos["/velodyne_left"] == "VOLATILE"
        assert {c.topic: c.msgtype for c in reader.connections}["/tf_static"] == "tf2_msgs/msg/TFMessage"


def test_ros_tools_accept_the_bag(tmp_path: Path) -> None:
    src, out = tmp_path / "drive.mcap", tmp_path / "bag"
    write_drive(src, seconds=0.3)
    assert main(["export", "ros2", str(src), "-o", str(out), "--quiet"]) == 0
    tree = subprocess.run(
        [tool("pymcap-cli"), "tftree", str(out / "bag.mcap")], capture_output=True, text=True, timeout=60
    )
    assert tree.returncode == 0 and "Static: 3" in tree.stdout and "velodyne_right" in tree.stdout, (
        tree.stdout
    )
    ros1 = tmp_path / "drive.bag"
    to_ros1(out, ros1)
    from rosbags.rosbag1 import Reader

    with Reader(ros1) as r:
        assert r.message_count == sum(1 for _ in McapReader(src).messages()) - 2  # /tf_static: 3 -> 1
        assert {c.topic: c.msgtype for c in r.connections}["/velodyne_left"] == "sensor_msgs/msg/PointCloud2"


def test_bad_exports_are_one_line_and_leave_nothing(tmp_path: Path, capsys) -> None:
    src = tmp_path / "drive.mcap"
    write_drive(src, seconds=0.2)
    taken = tmp_path / "taken"
    taken.mkdir()
    assert main(["export", "ros2", str(src), "-o", str(taken), "--quiet"]) != 0
    assert "exists (give --force" in capsys.readouterr().err and not any(taken.iterdir())
    assert main(["export", "ros2", str(src), "-o", str(taken), "--quiet", "--force"]) != 0
    assert "is no rosbag2 folder" in capsys.readouterr().err
    only_json = tmp_path / "samples.mcap"
    with McapWriter(only_json) as w:
        w.write_raw("/odd", "custom.Thing", "cbor", "", b"", b"\xa0", T0, T0, 0)
    out = tmp_path / "nothing"
    assert main(["export", "ros2", str(only_json), "-o", str(out), "--quiet"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no topic has a ROS 2 type" in err[0] and "/odd" in err[0]
    assert not out.exists() and not any(p.name.startswith(".nothing") for p in tmp_path.iterdir())


@pytest.mark.parametrize(
    ("topic", "name"),
    [
        ("/unloc/estimate/L1+C1+R", "/unloc/estimate/L1_C1_R"),
        ("/velodyne_left", "/velodyne_left"),
        ("/x/1a", "/x/_1a"),
    ],
)
def test_topic_names_are_made_valid_for_ros2(topic: str, name: str) -> None:
    from unloc_stream.mcap.ros2_types import ros2_topic

    assert ros2_topic(topic) == name


def test_the_json_of_other_unloc_messages_travels_as_text(tmp_path: Path) -> None:
    src, out = tmp_path / "s.mcap", tmp_path / "s_bag"
    status = {
        "name": "w",
        "model_id": "m",
        "timestamp_ns": 1,
        "uptime_s": 0.0,
        "sensors_selected": [],
        "sensors_alive": [],
        "sensors": {},
        "estimates_published": 0,
        "predictions_skipped": 0,
        "latency_ms": {"count": 0},
        "state": "starting",
        "message": "",
    }
    with McapWriter(src) as w:
        w.write("/unloc/worker/w/status", "unloc.WorkerStatus", status, T0)
    assert main(["export", "ros2", str(src), "-o", str(out), "--quiet"]) == 0
    ((_, text),) = _bag(out)["/unloc/worker/w/status"]
    assert json.loads(text.data) == status


def test_a_posed_cloud_is_moved_into_its_frame(tmp_path: Path) -> None:
    src, out = tmp_path / "p.mcap", tmp_path / "p_bag"
    pts = np.zeros(2, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    pts["x"], pts["intensity"] = [1.0, 2.0], [5.0, 6.0]
    with McapWriter(src) as w:  # the cloud's origin 10 m along y, turned 90 degrees about z
        w.write(
            "/lidar",
            "foxglove.PointCloud",
            fm.point_cloud(pts, T0, "lidar", (0, 10, 0), (0, 0, 0.7071068, 0.7071068)),
            T0,
        )
    assert main(["export", "ros2", str(src), "-o", str(out), "--quiet"]) == 0
    ((_, pc2),) = _bag(out)["/lidar"]
    got = np.frombuffer(bytes(pc2.data), dtype=pts.dtype)
    assert (
        np.allclose(got["x"], 0, atol=1e-5)
        and np.allclose(got["y"], [11, 12])
        and list(got["intensity"]) == [5, 6]
    )
