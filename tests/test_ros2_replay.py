"""`unloc replay --ros2`: the file's frames on rmw_zenoh's keys, in CDR with rmw_zenoh's attachment, with a
liveliness token per topic (/tf_static transient-local), between real processes."""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

from live_helpers import GT_TOPIC, processes, session, unloc, wait_for, write_drive

from unloc_stream.live.config import free_port
from unloc_stream.mcap import foxglove_msgs as fm
from unloc_stream.mcap.reader import McapReader

DOMAIN = 9


def test_replay_publishes_the_frames_for_ros2_nodes(tmp_path: Path) -> None:
    import zenoh
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    src = tmp_path / "drive.mcap"
    write_drive(src, seconds=1.0)
    port = free_port()
    got: dict[str, list[tuple[bytes, bytes]]] = {}

    def take(s: Any) -> None:
        got.setdefault(str(s.key_expr), []).append((s.payload.to_bytes(), s.attachment.to_bytes()))

    with processes(tmp_path) as procs, session(port, listen=True) as sess:
        sub = sess.declare_subscriber(f"{DOMAIN}/**", zenoh.handlers.Callback(take))
        tokens: list[str] = []
        try:
            rep = procs.start(
                "replay",
                unloc(
                    "replay",
                    str(src),
                    "--quiet",
                    "--ros2",
                    "--domain",
                    str(DOMAIN),
                    "--wait-subscribers",
                    "3",
                    "--prefix",
                    "unloc/r2",
                    "--connect",
                    f"tcp/127.0.0.1:{port}",
                ),
            )

            def seen() -> list[str] | None:
                keys = [
                    str(r.ok.key_expr)
                    for r in sess.liveliness().get(f"@ros2_lv/{DOMAIN}/**", timeout=0.5)
                    if r.ok is not None
                ]
                return keys if len(keys) >= 6 else None

            tokens = wait_for(seen, 30.0, "the replay's ROS 2 tokens")
            assert rep.wait(timeout=60) == 0, procs.stderr("replay")
        finally:
            sub.undeclare()
    with McapReader(src) as r:
        source = {}
        for m in r.messages(topics=["/velodyne_left"]):
            source[m.log_time_ns] = m.data
    key = next(
        k for k in got if k.startswith(f"{DOMAIN}/velodyne_left/sensor_msgs::msg::dds_::PointCloud2_/")
    )
    assert key.endswith(store.hash_rihs01("sensor_msgs/msg/PointCloud2"))
    assert len(got[key]) >= len(source) - 2  # the first ones may go before the subscription matched
    for payload, att in got[key]:
        cloud = store.deserialize_cdr(payload, "sensor_msgs/msg/PointCloud2")
        seq, ts, n, _gid = struct.unpack("<qqB16s", att)
        pb = fm.message_class("foxglove.PointCloud")()
        pb.ParseFromString(source[ts])
        assert bytes(cloud.data) == pb.data and n == 16 and seq >= 1
    odom = next(
        k for k in got if k.startswith(f"{DOMAIN}/ground_truth/velodyne_left/nav_msgs::msg::dds_::Odometry_/")
    )
    assert store.deserialize_cdr(got[odom][0][0], "nav_msgs/msg/Odometry").child_frame_id == "base_link"
    publishers = {t.split("/")[9]: t.split("/")[-1] for t in tokens if "/MP/" in t}
    assert {"%velodyne_left", "%mono_left", "%tf_static", "%" + GT_TOPIC.strip("/").replace("/", "%")} <= set(
        publishers
    )
    assert publishers["%tf_static"].startswith("1:1:1,") and publishers["%velodyne_left"].startswith(
        "1:2:1,10:"
    )
    assert sum("/NN/" in t for t in tokens) == 1
