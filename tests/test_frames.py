"""REP-103/105 frames of converted files: the errors and the sensors' world poses are those of the dataset's
own frames, the tree is complete, cameras are calibrated, estimates carry /tf and LocationFix."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tools.fixtures.mcap_dump import metadata, read_all
from tools.fixtures.oxford import OXFORD_EXTRINSICS
from tools.fixtures.oxford_sequence import write_oxford_sequence
from unloc_core import geometry
from unloc_stream import frames, utm
from unloc_stream.batch.scoring import score_recorded
from unloc_stream.cli.main import main
from unloc_stream.datasets.oxford import sensor_pose_in_vehicle
from unloc_stream.errors import UnlocError
from unloc_stream.mcap import foxglove_msgs as fm
from unloc_stream.mcap.writer import McapWriter


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """A 0.6 s Oxford drive with INS, VO, radar, one LiDAR and calibrated cameras, converted once."""
    tmp = tmp_path_factory.mktemp("frames")
    write_oxford_sequence(tmp / "seq", duration_s=0.6,
                          sensors=("radar", "velodyne_left", "mono_left", "stereo"), with_models=True)
    out = tmp / "out.mcap"
    assert main(["convert", "oxford", str(tmp / "seq"), "-o", str(out), "--jobs", "0", "--quiet",
                 "--models", str(tmp / "seq" / "models")]) == 0
    return out, read_all(out), metadata(out)


def _poses(msgs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.array([m.log_time for m in msgs], dtype=np.int64)
    p = np.array([[m.value.pose.position.x, m.value.pose.position.y, m.value.pose.position.z] for m in msgs])
    q = np.array([[m.value.pose.orientation.x, m.value.pose.orientation.y, m.value.pose.orientation.z,
                   m.value.pose.orientation.w] for m in msgs])
    return t, p, q


def _write_scored(path: Path, frame: str, t: np.ndarray, truth: tuple, est: tuple) -> None:
    """A file with /ground_truth/radar and one estimate channel, all in `frame`."""
    with McapWriter(path) as w:
        for k, stamp in enumerate(t.tolist()):
            w.write("/ground_truth/radar", fm.POSE_IN_FRAME,
                    fm.pose_in_frame(stamp, frame, truth[0][k], truth[1][k]), stamp)
            p, q = est[0][k], est[1][k]
            w.write("/unloc/estimate/R", "unloc.PoseEstimate", {
                "timestamp_ns": stamp, "frame_id": frame, "combination": "R", "sensors": [], "model_id": "m",
                "latency_ms": 1.0, "sample_index": k,
                "pose": {"position": dict(zip("xyz", map(float, p), strict=True)),
                         "orientation": dict(zip("xyzw", map(float, q), strict=True))}}, stamp)


def test_errors_are_the_same_in_the_old_and_the_new_frames(drive, tmp_path):
    _, msgs, meta = drive
    t, p_map, q_map = _poses(msgs["/ground_truth/radar"])
    assert {m.value.frame_id for m in msgs["/ground_truth/radar"]} == {"map"}
    rng = np.random.default_rng(3)
    delta = geometry.pose_to_matrix(rng.normal(0, 0.5, (len(t), 3)),
                                    Rotation.from_rotvec(rng.normal(0, 0.03, (len(t), 3))).as_quat())
    est = geometry.matrix_to_pose(geometry.pose_to_matrix(p_map, q_map) @ delta)
    # The same truth and estimates in the dataset's own frames, as files converted before held them.
    old_truth = frames.native_poses_from_map(meta["frames"], p_map, q_map)
    old_est = frames.native_poses_from_map(meta["frames"], *est)
    assert old_truth[0][0, 0] > 5e6 and old_truth[0][0, 2] < 0  # UTM northing; z down (114 m up)
    _write_scored(tmp_path / "new.mcap", "map", t, (p_map, q_map), est)
    _write_scored(tmp_path / "old.mcap", "world", t, old_truth, old_est)
    new = score_recorded(tmp_path / "new.mcap").tracks["R"].errors()
    old = score_recorded(tmp_path / "old.mcap").tracks["R"].errors()
    np.testing.assert_allclose(new.translation_m, old.translation_m, atol=1e-6)
    np.testing.assert_allclose(new.rotation_deg, old.rotation_deg, atol=1e-6)
    assert new.translation_m.mean() > 0.3  # the errors are there, and the same
    # The per-axis errors only trade names: ENU x is NED y; yaw, roll and pitch keep their magnitudes.
    np.testing.assert_allclose(np.abs(new.axis[:, [1, 0, 2]]), np.abs(old.axis[:, :3]), atol=1e-6)
    np.testing.assert_allclose(np.abs(new.axis[:, 3:]), np.abs(old.axis[:, 3:]), atol=1e-6)
    # Estimates in one frame against truth in the other: one clear error, no numbers.
    with pytest.raises(UnlocError, match=r"estimates are in frame world but the truth .* in map"):
        score_recorded(tmp_path / "old.mcap", tmp_path / "new.mcap")


def test_map_base_link_sensor_composes_to_the_old_sensor_pose(drive):
    _, msgs, meta = drive
    tf = {m.value.child_frame_id: m.value for m in msgs["/tf_static"]}
    tf_dyn = {m.log_time: m.value for m in msgs["/tf"]}
    assert {v.parent_frame_id for v in tf_dyn.values()} == {"map"}
    assert {v.child_frame_id for v in tf_dyn.values()} == {"base_link"}
    t_world_map, t_base_vehicle = frames.native_transforms(meta["frames"])
    for sensor in ("radar", "velodyne_left", "mono_left"):
        s = tf[sensor]
        assert s.parent_frame_id == "base_link"
        t_base_sensor = geometry.pose_to_matrix(
            np.array([s.translation.x, s.translation.y, s.translation.z]),
            np.array([s.rotation.x, s.rotation.y, s.rotation.z, s.rotation.w]))
        for stamp in sorted(tf_dyn)[1:4]:
            d = tf_dyn[stamp]
            t_map_base = geometry.pose_to_matrix(
                np.array([d.translation.x, d.translation.y, d.translation.z]),
                np.array([d.rotation.x, d.rotation.y, d.rotation.z, d.rotation.w]))
            now = t_world_map @ t_map_base @ t_base_sensor
            # Before: T_world_vehicle (the map pose in the old frames) times the SDK's extrinsics.
            p_old, q_old = frames.native_poses_from_map(meta["frames"], t_map_base[:3, 3],
                                                        geometry.matrix_to_pose(t_map_base)[1])
            before = geometry.pose_to_matrix(p_old[0], q_old[0]) @ sensor_pose_in_vehicle(
                sensor, OXFORD_EXTRINSICS[sensor])
            np.testing.assert_allclose(now, before, atol=1e-6)
        np.testing.assert_allclose(t_base_vehicle[:3, :3], np.diag([1.0, -1.0, -1.0]))


def test_tf_follows_the_ground_truth_and_cameras_are_calibrated(drive):
    _, msgs, meta = drive
    gt = {m.log_time: m.value for m in msgs["/gps/ins"]}
    tf = msgs["/tf"]
    assert len(tf) >= 20  # the INS rate (50 Hz) over 0.6 s
    for m in tf:
        if m.log_time in gt:
            g = gt[m.log_time].pose.position
            assert (m.value.translation.x, m.value.translation.y) == pytest.approx((g.x, g.y), abs=1e-6)
    assert meta["frames"]["map_origin_x"] == "600000.0" and meta["frames"]["map_origin_y"] == "5700000.0"
    cal = msgs["/mono_left/calibration"]
    assert len(cal) == len(msgs["/mono_left"])
    c = cal[0].value
    model = meta["camera_model/mono_left"]
    assert c.frame_id == "mono_left_optical" and (c.width, c.height) == (64, 64)
    assert list(c.K) == pytest.approx([float(model["fx"]), 0, float(model["cx"]), 0, float(model["fy"]),
                                       float(model["cy"]), 0, 0, 1])
    assert msgs["/mono_left"][0].value.frame_id == "mono_left"  # the image itself is as it was


@pytest.mark.parametrize(("zone", "easting", "northing", "lat", "lon"), [
    ("30U", 620057.410348, 5735848.358489, 51.760642, -1.260381),  # a real Oxford ins.csv row (FORMATS §1.8)
    ("31N", 500000.0, 0.0, 0.0, 3.0),  # the equator on zone 31's central meridian
    ("55H", 500000.0, 10_000_000.0, 0.0, 147.0),  # the equator from the south (false northing)
])
def test_utm_to_wgs84_known_points(zone, easting, northing, lat, lon):
    got = utm.utm_to_wgs84(easting, northing, zone)
    assert got == pytest.approx((lat, lon), abs=1e-6)


def test_utm_zones_are_checked():
    assert utm.parse_zone("30U") == (30, True) and utm.parse_zone("55H") == (55, False)
    for bad in ("", "61U", "30I", "U30", "30UU"):
        with pytest.raises(ValueError, match="UTM zone"):
            utm.parse_zone(bad)
    assert frames.geographic({"utm_zone": "none", "map_origin_x": "0"}) is None


def test_ros2_export_follows_the_frames(drive, tmp_path):
    from rosbags.highlevel import AnyReader

    from unloc_stream.batch.ros2_export import export_ros2

    src, _, _ = drive
    export_ros2(src, tmp_path / "bag", progress=False)
    got: dict[str, list] = {}
    with AnyReader([tmp_path / "bag"]) as reader:
        for conn, _t, raw in reader.messages():
            got.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
    tf = got["/tf"][0].transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id) == ("map", "base_link")
    static = {t.child_frame_id: t.header.frame_id for m in got["/tf_static"] for t in m.transforms}
    assert static["mono_left"] == "base_link" and static["mono_left_optical"] == "mono_left"
    info = got["/mono_left/calibration"][0]
    assert info.header.frame_id == "mono_left_optical" and info.width == 64 and info.k[0] > 0
    odom = got["/ground_truth/radar"][0]
    assert (odom.header.frame_id, odom.child_frame_id) == ("map", "base_link")


def test_scene_check_resolves_every_frame_to_map(drive, tmp_path):
    from tools.scene_check import check

    src, msgs, meta = drive
    assert check(src) == []
    # A scored file of this drive: the truth and an estimate on /tf, the estimate also as a LocationFix.
    from unloc_stream.frames import EstimateFrames

    t, p, q = _poses(msgs["/ground_truth/radar"])
    scored = tmp_path / "scored.mcap"
    est = EstimateFrames(meta["frames"])
    with McapWriter(scored) as w:
        for m in msgs["/tf_static"]:
            w.write("/tf_static", fm.FRAME_TRANSFORM, m.value, m.log_time)
        for k, stamp in enumerate(t.tolist()):
            est.write_truth(w, stamp, "map", p[k], q[k])
            est.write_estimate(w, stamp, "R", "map", p[k] + 0.5, q[k])
            w.write("/unloc/pose/R", fm.POSE_IN_FRAME,
                    fm.pose_in_frame(stamp, "map", p[k] + 0.5, q[k]), stamp)
    assert check(scored) == []
    fixes = read_all(scored)["/unloc/fix/R"]
    lat, lon = fixes[0].value.latitude, fixes[0].value.longitude
    assert 51.6 < lat < 51.9 and -1.5 < lon < -1.0  # the synthetic drive is in Oxford
    # A frame outside the tree is named.
    broken = tmp_path / "broken.mcap"
    with McapWriter(broken) as w:
        w.write("/gps/ins", fm.POSE_IN_FRAME, fm.pose_in_frame(5, "world", (0, 0, 0), (0, 0, 0, 1)), 5)
    (line,) = check(broken)
    assert "/gps/ins: 1 message(s) whose frame 'world' does not resolve to map" in line


def test_a_checkpoint_records_its_frame_and_is_not_scored_in_another(drive, tmp_path):
    from unloc_stream.batch.scoring import check_model_frame
    from unloc_stream.batch.training import training_frame
    from unloc_stream.errors import ConfigError

    src, _, _ = drive
    old = tmp_path / "old.mcap"
    with McapWriter(old) as w:  # a file of the older converter: no frames metadata, poses in world
        w.write("/gps/ins", fm.POSE_IN_FRAME, fm.pose_in_frame(5, "world", (0, 0, 0), (0, 0, 0, 1)), 5)
    frame = training_frame([src, src])
    assert frame == {"frame_id": "map", "map_origin": [600000.0, 5700000.0, 0.0], "utm_zone": "30U"}
    assert training_frame([old]) == {"frame_id": "world"}
    with pytest.raises(ConfigError, match=r"old.mcap: its poses are in world, those of .*out.mcap in map "
                                          r"\(origin 600000, 5700000, 0; zone 30U\)"):
        training_frame([src, old])
    check_model_frame(Path("m.pt"), {"frame": frame}, src)  # the same frame: fine
    check_model_frame(Path("m.pt"), {}, src)  # a checkpoint that does not say: taken as it is
    with pytest.raises(UnlocError, match=r"m.pt: trained on poses in world but .*out.mcap has them in map"):
        check_model_frame(Path("m.pt"), {"frame": {"frame_id": "world"}}, src)


def test_vo_chain_in_odom_agrees_with_the_ground_truth(drive, tmp_path):
    _, msgs, _ = drive
    static = {m.value.child_frame_id: m.value for m in msgs["/tf_static"]}
    o = static["odom"]
    t_map_odom = geometry.pose_to_matrix(np.array([o.translation.x, o.translation.y, o.translation.z]),
                                         np.array([o.rotation.x, o.rotation.y, o.rotation.z, o.rotation.w]))
    t_vo, p_vo, q_vo = _poses(msgs["/vo"])
    t_gt, p_gt, _ = _poses(msgs["/gps/ins"])
    # /vo placed in map by map -> odom follows the INS truth (the fixture's VO is the true motion).
    truth = np.stack([np.interp(t_vo[:5], t_gt, p_gt[:, a]) for a in range(3)], axis=1)
    in_map = t_map_odom[None] @ geometry.pose_to_matrix(p_vo[:5], q_vo[:5])
    np.testing.assert_allclose(in_map[:, :3, 3], truth, atol=0.01)
    assert np.linalg.norm(truth[-1] - truth[0]) > 0.5  # it moved
    # Without INS the VO is the ground truth: odom and map coincide.
    write_oxford_sequence(tmp_path / "vo", duration_s=0.5, sensors=("stereo",), with_ins=False,
                          with_gps=False, with_radar_odometry=False)
    out = tmp_path / "vo.mcap"
    assert main(["convert", "oxford", str(tmp_path / "vo"), "-o", str(out), "--jobs", "0", "--quiet"]) == 0
    odom = {m.value.child_frame_id: m.value for m in read_all(out)["/tf_static"]}["odom"]
    assert (odom.translation.x, odom.translation.y, odom.translation.z) == pytest.approx((0, 0, 0), abs=1e-9)
    assert abs(odom.rotation.w) == pytest.approx(1.0, abs=1e-12)


NODE_CHECK = Path(__file__).resolve().parents[1] / "tools" / "scene_check_node"


@pytest.mark.skipif(shutil.which("node") is None or not (NODE_CHECK / "node_modules/@mcap/core").is_dir(),
                    reason="node and `npm ci --prefix tools/scene_check_node` needed")
def test_foxglove_typescript_reader_resolves_every_frame(drive, tmp_path):
    src, _, _ = drive
    broken = tmp_path / "broken.mcap"
    with McapWriter(broken, compression="zstd") as w:
        w.write("/gps/ins", fm.POSE_IN_FRAME, fm.pose_in_frame(5, "world", (0, 0, 0), (0, 0, 0, 1)), 5)
    res = subprocess.run(["node", str(NODE_CHECK / "check.mjs"), str(src), str(broken)], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 1
    assert "every frame_id resolves to map (@mcap/core)" in res.stdout
    assert "broken.mcap: /gps/ins: 1 message(s) whose frame 'world' does not resolve to map" in res.stderr



@pytest.mark.skipif(shutil.which("node") is None
                    or not (NODE_CHECK / "node_modules/@foxglove/ws-protocol").is_dir(),
                    reason="node and `npm ci --prefix tools/scene_check_node` needed")
def test_foxglove_ws_client_resolves_every_frame_of_the_live_view(drive, tmp_path):
    """A replay and a worker seen through `unloc view` by @foxglove/ws-protocol's client: every frame,
    the estimates' included, resolves to map; a topic in a frame outside the tree is named."""
    from live_helpers import processes, tiny_checkpoint, unloc, wait_for

    from unloc_stream.live.config import free_port
    from unloc_stream.live.worker import worker_token_key
    from unloc_stream.mcap.reader import McapReader

    src, msgs, _ = drive
    played = tmp_path / "played.mcap"
    with McapReader(src) as r, McapWriter(played, compression="zstd") as w:
        for m in r.messages():
            w.write_raw(m.topic, m.schema_name, m.message_encoding, m.schema_encoding, m.schema_data, m.data,
                        m.log_time_ns, m.publish_time_ns, m.sequence)
        t = m.log_time_ns
        w.write("/stray", fm.POSE_IN_FRAME, fm.pose_in_frame(t, "world", (0, 0, 0), (0, 0, 0, 1)), t)
    ckpt = tiny_checkpoint(tmp_path / "tiny.pt", sensors=("velodyne_left",))
    zenoh, prefix = f"tcp/127.0.0.1:{free_port()}", "unloc/fv"
    with processes(tmp_path) as procs:
        procs.start("view", unloc("view", "--port", "0", "--prefix", prefix, "--listen", zenoh))
        url = wait_for(lambda: re.search(r"serving on (ws://\S+)", procs.stdout("view")), 30.0, "the view")[1]
        procs.start("worker", unloc("localize", "--model", str(ckpt), "--prefix", prefix, "--connect", zenoh))
        check = procs.start("check", ["node", str(NODE_CHECK / "live.mjs"), url, "--idle", "3",
                                      "--timeout", "90"])
        wait_for(lambda: "connected to unloc" in procs.stdout("check"), 20.0, "the ws-protocol client")
        replay = procs.start("replay", unloc("replay", str(played), "--quiet", "--prefix", prefix,
                                             "--connect", zenoh, "--wait-subscribers", "10",
                                             "--wait-for", worker_token_key(prefix, "worker")))
        assert replay.wait(timeout=60) == 0, procs.stderr("replay")
        assert check.wait(timeout=30) == 1, procs.stderr("check")
        out, err = procs.stdout("check"), procs.stderr("check")
    assert err.strip().splitlines() == [
        f"{url}: /stray: 1 message(s) whose frame 'world' does not resolve to map (the first at {t} ns)"], err
    assert f"{url}: /tf links: map -> base_link, map -> base_link/worker\n" in out
    # Every message of the drive came through (the view may repeat one sent while the client subscribed).
    got = int(re.search(r": (\d+) messages on \d+ channels, 1 topic\(s\) do not resolve", out)[1])
    assert got >= sum(len(v) for v in msgs.values()) + 1


def test_a_utm_like_world_gets_a_grid_corner_origin_and_no_zone(tmp_path):
    from tools.fixtures.apollo import write_apollo_session

    info = write_apollo_session(tmp_path / "s", frames=4, points=200)
    table = info.root / "poses" / "gt_poses.txt"
    rows = [line.split() for line in table.read_text().splitlines()]
    for r in rows:  # the same drive in UTM-like coordinates (San Jose: ~ 590 km E, 4 136 km N)
        r[2], r[3] = repr(float(r[2]) + 590_123.0), repr(float(r[3]) + 4_136_456.0)
    table.write_text("\n".join(" ".join(r) for r in rows) + "\n")
    out = tmp_path / "a.mcap"
    assert main(["convert", "apollo", str(tmp_path / "s"), "-o", str(out), "--quiet", "--jobs", "0"]) == 0
    meta = metadata(out)["frames"]
    assert (meta["map_origin_x"], meta["map_origin_y"]) == ("500000.0", "4100000.0")
    assert meta["geographic_origin"] == "none: the UTM zone is unknown" and "utm_zone" not in meta
    _, p, _ = _poses(read_all(out)["/ground_truth/lidar"])
    np.testing.assert_allclose(p, np.asarray(info.xyz) + np.array([90_123.0, 36_456.0, 0.0]), atol=1e-6)


def test_a_drive_through_a_ros2_bag_keeps_its_frames(drive, tmp_path):
    from unloc_stream.batch.ros2_export import export_ros2

    src, msgs, _ = drive
    export_ros2(src, tmp_path / "bag", progress=False)
    out = tmp_path / "back.mcap"
    spec = "mono_left=/mono_left,velodyne_left=/velodyne_left,poses=/ground_truth/velodyne_left"
    assert main(["convert", "rosbag", str(tmp_path / "bag"), "-o", str(out), "--map", spec, "--quiet"]) == 0
    before = {m.value.child_frame_id: m.value for m in msgs["/tf_static"]}
    after = {m.value.child_frame_id: m.value for m in read_all(out)["/tf_static"]}
    for child in ("mono_left", "mono_left_optical", "velodyne_left"):
        a, b = after[child], before[child]
        assert a.parent_frame_id == b.parent_frame_id
        assert [a.rotation.x, a.rotation.y, a.rotation.z, a.rotation.w] == pytest.approx(
            [b.rotation.x, b.rotation.y, b.rotation.z, b.rotation.w])
