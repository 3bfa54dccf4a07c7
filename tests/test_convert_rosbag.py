"""`unloc convert rosbag`: ROS 2 and ROS 1 bags (written with rosbags) become the same file as their
source: frames byte for byte, the ground truth at every frame, the samples."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from live_helpers import GT_TOPIC, write_drive
from ros_tools import to_ros1

from tools.fixtures.mcap_dump import attachments
from unloc_stream.cli.main import main
from unloc_stream.datasets.convert import ConvertSettings, convert
from unloc_stream.datasets.rosbag import RosbagSettings
from unloc_stream.errors import ConfigError
from unloc_stream.mcap.decode import decode
from unloc_stream.mcap.reader import McapReader

MAP = f"velodyne_left=/velodyne_left,L2=/velodyne_right,mono_left=/mono_left,poses={GT_TOPIC}"


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """A drive, its ROS 2 export and that bag converted to ROS 1."""
    tmp = tmp_path_factory.mktemp("rosbag")
    src, ros2, ros1 = tmp / "drive.mcap", tmp / "drive_ros2", tmp / "drive.bag"
    write_drive(src, seconds=1.0)
    assert main(["export", "ros2", str(src), "-o", str(ros2), "--quiet"]) == 0
    to_ros1(ros2, ros1)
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
    assert sorted(tf) == ["mono_left", "mono_left_optical", "velodyne_left", "velodyne_right"]
    assert tf["mono_left"].parent_frame_id == "base_link"  # the bag's `vehicle` read as its base_link
    assert tf["mono_left_optical"].parent_frame_id == "mono_left"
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


def test_rosbag_settings_are_the_library_path_and_refuse_other_datasets_options(bags, tmp_path: Path,
                                                                                  capsys) -> None:
    """convert("rosbag", ..., RosbagSettings(map=...)) writes the bytes `unloc convert rosbag --map` writes
    and records the map; an option of another dataset is refused for a bag, and --map for another dataset."""
    _src, ros2, _ros1 = bags
    by_cli, by_lib = tmp_path / "cli.mcap", tmp_path / "lib.mcap"
    assert main(["convert", "rosbag", str(ros2), "-o", str(by_cli), "--map", MAP, "--quiet"]) == 0
    convert("rosbag", ros2, by_lib, ConvertSettings(quiet=True), RosbagSettings(map=MAP))
    assert by_lib.read_bytes() == by_cli.read_bytes()
    facts = json.loads(attachments(by_lib)["unloc/convert.json"])
    assert facts["dataset"] == "rosbag" and facts["options"]["map"] == MAP
    with pytest.raises(ConfigError, match="--map 'velodyne_left': expected SENSOR=/topic"):
        RosbagSettings(map="velodyne_left")
    out = tmp_path / "x.mcap"
    for argv, message in [
        (["rosbag", str(ros2), "--map", MAP, "--radar-cartesian"], "--radar-cartesian is an option of"),
        (["rosbag", str(ros2), "--map", MAP, "--time-offset", "3"], "--time-offset is an option of kitti"),
        (["kitti", str(tmp_path), "--map", MAP], "--map is an option of rosbag, not of kitti"),
    ]:
        assert main(["convert", *argv, "-o", str(out), "--quiet"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], (argv, err)
        assert not out.exists()


def _header(types, ns: int, frame: str):
    return types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame
    )


def test_a_hand_written_bag_of_every_sensor_kind(tmp_path: Path) -> None:
    """Clouds with ring and time, a padded colour camera, a PNG camera and radar, PoseStamped poses,
    /tf_static extrinsics; a pose at every 50 ms, frames at 100 ms, header stamps 1 ms before bag time."""
    import cv2
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    t = store.types
    bag, out = tmp_path / "hand", tmp_path / "hand.mcap"
    t0 = 1_600_000_000_000_000_000
    rng = np.random.default_rng(3)
    pts = np.zeros(
        50,
        dtype=[
            ("x", "<f4"),
            ("y", "<f4"),
            ("z", "<f4"),
            ("pad", "<f4"),
            ("intensity", "<f4"),
            ("ring", "<u2"),
            ("time", "<f4"),
        ],
    )
    for c in ("x", "y", "z", "intensity"):
        pts[c] = rng.normal(size=50)
    pts["ring"], pts["time"] = np.arange(50) % 32, np.linspace(0, 0.1, 50)
    fields = [
        t["sensor_msgs/msg/PointField"](name=n, offset=pts.dtype.fields[n][1], datatype=d, count=1)
        for n, d in (("x", 7), ("y", 7), ("z", 7), ("intensity", 7), ("ring", 4), ("time", 7))
    ]
    colour = rng.integers(0, 255, (6, 8, 3), dtype=np.uint8)
    padded = np.zeros((6, 32), dtype=np.uint8)
    padded[:, :24] = colour.reshape(6, 24)
    grey = rng.integers(0, 255, (10, 12), dtype=np.uint8)
    png = cv2.imencode(".png", grey)[1].tobytes()
    with Writer(bag, version=9) as w:
        c_pc = w.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=store)
        c_im = w.add_connection("/cam", "sensor_msgs/msg/Image", typestore=store)
        c_ci = w.add_connection("/cam2", "sensor_msgs/msg/CompressedImage", typestore=store)
        c_ra = w.add_connection("/radar", "sensor_msgs/msg/CompressedImage", typestore=store)
        c_po = w.add_connection("/pose", "geometry_msgs/msg/PoseStamped", typestore=store)
        c_tf = w.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=store)
        tf = t["geometry_msgs/msg/TransformStamped"](
            header=_header(t, t0, "base_link"),
            child_frame_id="lidar_link",
            transform=t["geometry_msgs/msg/Transform"](
                translation=t["geometry_msgs/msg/Vector3"](x=0.5, y=0, z=1.8),
                rotation=t["geometry_msgs/msg/Quaternion"](x=0, y=0, z=0, w=1),
            ),
        )
        w.write(c_tf, t0, store.serialize_cdr(t["tf2_msgs/msg/TFMessage"](transforms=[tf]), c_tf.msgtype))
        for k in range(20):
            ns = t0 + k * 50_000_000
            pose = t["geometry_msgs/msg/Pose"](
                position=t["geometry_msgs/msg/Point"](x=k * 0.5, y=1.0, z=0.0),
                orientation=t["geometry_msgs/msg/Quaternion"](x=0, y=0, z=0, w=1),
            )
            w.write(
                c_po,
                ns,
                store.serialize_cdr(
                    t["geometry_msgs/msg/PoseStamped"](header=_header(t, ns, "map"), pose=pose), c_po.msgtype
                ),
            )
        for k in range(1, 9):
            ns = t0 + k * 100_000_000
            h = _header(t, ns - 1_000_000, "lidar_link")
            w.write(
                c_pc,
                ns,
                store.serialize_cdr(
                    t["sensor_msgs/msg/PointCloud2"](
                        header=h,
                        height=1,
                        width=50,
                        fields=fields,
                        is_bigendian=False,
                        point_step=pts.dtype.itemsize,
                        row_step=pts.dtype.itemsize * 50,
                        data=np.frombuffer(pts.tobytes(), np.uint8),
                        is_dense=True,
                    ),
                    c_pc.msgtype,
                ),
            )
            w.write(
                c_im,
                ns,
                store.serialize_cdr(
                    t["sensor_msgs/msg/Image"](
                        header=_header(t, ns - 1_000_000, "cam"),
                        height=6,
                        width=8,
                        encoding="rgb8",
                        is_bigendian=0,
                        step=32,
                        data=padded.ravel(),
                    ),
                    c_im.msgtype,
                ),
            )
            for conn, frame in ((c_ci, "cam2"), (c_ra, "radar")):
                w.write(
                    conn,
                    ns,
                    store.serialize_cdr(
                        t["sensor_msgs/msg/CompressedImage"](
                            header=_header(t, ns - 1_000_000, frame),
                            format="png",
                            data=np.frombuffer(png, np.uint8),
                        ),
                        conn.msgtype,
                    ),
                )
    spec = "velodyne_left=/points,mono_left=/cam,mono_right=/cam2,radar=/radar,poses=/pose"
    assert main(["convert", "rosbag", str(bag), "-o", str(out), "--map", spec, "--quiet"]) == 0
    got = _by_topic(out)
    assert {k: len(v) for k, v in got.items() if not k.startswith("/ground")} == {
        "/velodyne_left": 8,
        "/mono_left": 8,
        "/mono_right": 8,
        "/radar": 8,
        "/tf_static": 6,  # four sensors and the two cameras' optical frames
        "/tf": 16,  # map -> base_link at every pose
        "/unloc/samples": 8,
    }
    first = {
        topic: decode(got[topic][0]) for topic in ("/velodyne_left", "/mono_left", "/mono_right", "/radar")
    }
    assert all(m.timestamp_ns == t0 + 99_000_000 for m in first.values())  # header stamps, not bag times
    cloud = first["/velodyne_left"].points
    assert cloud.dtype.names == ("x", "y", "z", "intensity", "ring", "time")
    for c in ("x", "y", "z", "intensity", "ring", "time"):
        assert np.array_equal(cloud[c], pts[c]), c
    assert first["/mono_left"].encoding == "rgb8" and np.array_equal(first["/mono_left"].image, colour)
    assert first["/mono_right"].encoding == "mono8" and np.array_equal(first["/mono_right"].image, grey)
    assert first["/radar"].data == png and first["/radar"].format == "png"
    gt = decode(got["/ground_truth/velodyne_left"][0])
    assert np.allclose(gt.position, [(99_000_000 / 50_000_000) * 0.5, 1.0, 0.0])  # interpolated at the stamp
    with McapReader(out) as r:
        tfs = {decode(m).child_frame_id: decode(m) for m in r.messages(topics=["/tf_static"])}
    assert tfs["velodyne_left"].parent_frame_id == "base_link" and np.allclose(
        tfs["velodyne_left"].translation, [0.5, 0, 1.8]
    )
    assert tfs["mono_left"].parent_frame_id == "base_link"  # no extrinsics in the bag: at the origin
