"""The live worker between real processes: on-demand sensors, dead publishers, garbage, the live view.

One worker process (a tiny random-weight checkpoint) and one replay process per sensor serve every
test of this module, in order; the test process is the hub of the loopback peer network.
"""

from __future__ import annotations

import contextlib
import json
import signal
import struct
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest
from live_helpers import (
    GT_TOPIC,
    EstimateTap,
    Procs,
    processes,
    query,
    session,
    tiny_checkpoint,
    unloc,
    wait_for,
    write_drive,
)

from unloc_stream.live.config import free_port, port_is_free
from unloc_stream.live.wire import WireTimes
from unloc_stream.live.worker import sensors_key, status_key
from unloc_stream.mcap import schemas

PREFIX = "unloc/wt"
ROS_DOMAIN = 7
NAME = "w1"
ALL = ["velodyne_left", "velodyne_right", "mono_left"]
# Two publisher processes: the right LiDAR alone (to be killed), and the rest.
GROUPS = {"right": ["/velodyne_right"], "rest": ["/velodyne_left", "/mono_left", GT_TOPIC, "/tf_static"]}


class Live:
    """The running system of this module."""

    def __init__(self, procs: Procs, port: int, drive: Path, sess: Any, view_port: int) -> None:
        self.procs = procs
        self.port = port
        self.drive = drive
        self.session = sess
        self.view_port = view_port
        self.tap = EstimateTap(sess, PREFIX, NAME)

    def start_group(self, group: str) -> None:
        """A looping replay of one group of topics in its own process."""
        self.procs.start(f"replay-{group}", unloc(
            "replay", str(self.drive), "--loop", "--quiet", "--wait-subscribers", "0", "--prefix", PREFIX,
            "--connect", f"tcp/127.0.0.1:{self.port}", "--topics", ",".join(GROUPS[group])))

    def status(self) -> dict[str, Any]:
        """The worker's status through its queryable."""
        return query(self.session, status_key(PREFIX, NAME), {"op": "status"})

    def estimates_after(self, t: float, n: int, timeout_s: float, what: str) -> list[dict[str, Any]]:
        """At least n estimates received after t."""
        return wait_for(lambda: (lambda e: e if len(e) >= n else None)(self.tap.since(t)), timeout_s, what)


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    tmp = tmp_path_factory.mktemp("live_worker")
    ckpt = tiny_checkpoint(tmp / "tiny.pt")
    drive = tmp / "drive.mcap"
    write_drive(drive, seconds=2.0)
    port, view_port = free_port(), free_port()
    with processes(tmp) as procs, session(port, listen=True) as sess:
        net = ["--prefix", PREFIX, "--connect", f"tcp/127.0.0.1:{port}"]
        procs.start("worker", unloc("localize", "--model", str(ckpt), "--name", NAME, "--ros2", "--domain",
                                    str(ROS_DOMAIN), *net))
        procs.start("view", unloc("view", "--port", str(view_port), *net))
        state = Live(procs, port, drive, sess, view_port)
        for group in GROUPS:
            state.start_group(group)
        try:
            wait_for(lambda: state.tap.since(0), 90.0, "the first estimate")
            yield state
        finally:
            state.tap.close()
            for name in list(procs.procs):
                if procs.procs[name].poll() is None:
                    procs.procs[name].send_signal(signal.SIGINT)
            for name in ("worker", "view"):
                try:
                    procs.procs[name].wait(timeout=15)
                except subprocess.TimeoutExpired:
                    pytest.fail(f"{name} did not stop on SIGINT: {procs.stderr(name)[-2000:]}")


def test_estimates_use_every_selected_sensor_with_the_pacing_time(live: Live) -> None:
    t = time.monotonic()
    ests = live.estimates_after(t, 5, 20.0, "estimates from all three sensors")
    full = [e for e in ests if {s["sensor"] for s in e["sensors"]} == set(ALL)]
    assert full, ests[-1]
    for est in full:
        schemas.validate("unloc.PoseEstimate", est)
        assert est["combination"] == "L1+L2+C1"
        assert est["timestamp_ns"] in {s["timestamp_ns"] for s in est["sensors"]}
        assert est["latency_ms"] > 0 and est["model_id"].startswith("sha256:")
    # Pacing: both LiDARs run at 20 Hz; the first selected one paces and gives the estimate its time
    # (another takes over only while it looks stalled, which a loaded machine can cause).
    paced_l1 = [e["timestamp_ns"] == {s["sensor"]: s["timestamp_ns"] for s in e["sensors"]}["velodyne_left"]
                for e in full]
    assert sum(paced_l1) >= 0.8 * len(paced_l1), paced_l1
    status = live.status()
    schemas.validate("unloc.WorkerStatus", status)
    assert status["state"] == "running" and sorted(status["sensors_alive"]) == sorted(ALL)
    assert status["fusion"] == "mean (equal weights)"  # the tiny checkpoint has no held-out errors
    assert status["estimates_published"] >= len(full)
    lat = status["latency_ms"]
    assert lat["count"] > 0 and lat["p95"] >= lat["p50"] > 0


def test_ros2_nodes_get_the_estimates_on_rmw_zenoh_keys(live: Live) -> None:
    """Keys, CDR payloads, attachments and liveliness tokens as rmw_zenoh's design has them, decoded here
    with rosbags' deserializer and Zenoh's own deserializer."""
    import re

    import zenoh
    from rosbags.typesys import Stores, get_typestore

    msgtype = "geometry_msgs/msg/PoseWithCovarianceStamped"
    store = get_typestore(Stores.ROS2_JAZZY)
    got: list[tuple[str, bytes, bytes, str]] = []
    def take(s: Any) -> None:
        got.append((str(s.key_expr), s.payload.to_bytes(), s.attachment.to_bytes(), str(s.encoding)))

    sub = live.session.declare_subscriber(f"{ROS_DOMAIN}/**", zenoh.handlers.Callback(take))
    try:
        wait_for(lambda: len(got) >= 4, 30.0, "four ROS 2 poses")
    finally:
        sub.undeclare()
    replies = live.session.liveliness().get(f"@ros2_lv/{ROS_DOMAIN}/**", timeout=5.0)
    tokens = sorted(str(r.ok.key_expr) for r in replies if r.ok is not None)
    type_hash = store.hash_rihs01(msgtype)
    assert re.fullmatch(r"RIHS01_[0-9a-f]{64}", type_hash)
    key = f"{ROS_DOMAIN}/unloc/pose/geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/{type_hash}"
    estimates = {e["timestamp_ns"]: e for e in live.tap.since(0)}
    sequences, gids = [], set()
    for k, payload, att, encoding in got:
        assert k == key and encoding.startswith("application/cdr")
        msg = store.deserialize_cdr(payload, msgtype)
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        seq, ts, gid_len, gid = struct.unpack("<qqB16s", att)  # rmw_zenoh: int64, int64, then 16 gid bytes
        assert (ts, gid_len, len(att)) == (stamp, 16, 33)
        sequences.append(seq)
        gids.add(gid)
        est = wait_for(lambda stamp=stamp: estimates.get(stamp) or {
            e["timestamp_ns"]: e for e in live.tap.since(0)}.get(stamp), 10.0, "its unloc estimate")
        p = msg.pose.pose.position
        assert (p.x, p.y, p.z) == tuple(est["pose"]["position"][c] for c in "xyz")
        assert msg.header.frame_id == est["frame_id"] and not msg.pose.covariance.any()
    assert sequences == list(range(sequences[0], sequences[0] + len(sequences))) and len(gids) == 1
    node = [t for t in tokens if "/NN/" in t]
    pub = [t for t in tokens if "/MP/" in t]
    assert len(node) == 1 and len(pub) == 1, tokens
    parts = pub[0].split("/")
    zid = parts[2]  # the worker's Zenoh session
    assert parts[:2] == ["@ros2_lv", str(ROS_DOMAIN)]
    assert zid in {str(z) for z in live.session.info.peers_zid()}
    assert parts[3:] == ["0", "1", "MP", "%", "%", f"unloc_{NAME}", "%unloc%pose",
                         "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_", type_hash,
                         "1:2:1,10:0,0:0,0:1,0,0"]
    assert node[0] == f"@ros2_lv/{ROS_DOMAIN}/{zid}/0/0/NN/%/%/unloc_{NAME}"


def test_setting_sensors_changes_the_estimates_that_follow(live: Live) -> None:
    key = sensors_key(PREFIX, NAME)
    reply = query(live.session, key, {"op": "set", "sensors": ["C1", "L2"]})
    schemas.validate("unloc.SensorsReply", reply)
    assert reply == {"ok": True, "sensors": ["mono_left", "velodyne_right"]}
    t = time.monotonic()
    # One prediction may have been under way with the old selection when the reply came.
    ests = live.estimates_after(t, 5, 10.0, "estimates after the change")[1:]
    assert all({s["sensor"] for s in e["sensors"]} <= {"mono_left", "velodyne_right"} for e in ests)
    assert any(e["combination"] == "C1+L2" for e in ests)
    # Each estimate has its pacing frame's time; the fastest selected sensor (L2, 20 Hz) paces while alive.
    paced = [{s["sensor"]: s["timestamp_ns"] for s in e["sensors"]}.get("velodyne_right") == e["timestamp_ns"]
             for e in ests]
    assert all(e["timestamp_ns"] in {s["timestamp_ns"] for s in e["sensors"]} for e in ests)
    assert sum(paced) >= 0.75 * len(paced), paced
    assert query(live.session, key, {"op": "get"}) == {"ok": True, "sensors": ["mono_left", "velodyne_right"]}

    bad = query(live.session, key, {"op": "set", "sensors": ["L1", "X9", "radar"]})
    schemas.validate("unloc.SensorsReply", bad)
    assert bad["ok"] is False and bad["unknown"] == ["X9", "radar"] and "X9" in bad["error"]
    assert bad["sensors"] == ["mono_left", "velodyne_right"]
    assert query(live.session, key, {"op": "get"})["sensors"] == ["mono_left", "velodyne_right"]

    assert query(live.session, key, {"op": "set", "sensors": ALL})["ok"] is True
    t = time.monotonic()
    ests = live.estimates_after(t, 3, 10.0, "estimates with all sensors again")
    assert any({s["sensor"] for s in e["sensors"]} == set(ALL) for e in ests)


def test_garbage_payload_is_counted_not_fatal(live: Live) -> None:
    key = f"{PREFIX}/velodyne_right"

    def bad_count() -> int:
        return live.status()["sensors"]["velodyne_right"]["bad_payloads"]

    def counted_after(put: Callable[[], None], before: int) -> Callable[[], bool]:
        def check() -> bool:
            # The worker keeps only a sensor's newest sample, so a real frame may hide one: send it again.
            put()
            return bad_count() > before
        return check

    before = bad_count()
    wait_for(counted_after(lambda: live.session.put(key, b"no attachment at all"), before), 10.0,
             "a payload without attachment counted", poll_s=0.2)
    assert "bad payload on /velodyne_right" in live.procs.stderr("worker")
    assert "attachment: sample has no attachment" in live.procs.stderr("worker")
    times = WireTimes(10**18, 10**18, 1, "/velodyne_right", 1).pack()
    middle = bad_count()
    wait_for(counted_after(lambda: live.session.put(
        key, b"\xff\x00garbage" * 10, encoding="application/protobuf;foxglove.PointCloud", attachment=times),
        middle), 10.0, "an undecodable payload counted", poll_s=0.2)
    assert live.procs.procs["worker"].poll() is None
    t = time.monotonic()
    live.estimates_after(t, 3, 5.0, "estimates after the garbage")


def test_unloc_sensors_client(live: Live) -> None:
    net = ["--prefix", PREFIX, "--connect", f"tcp/127.0.0.1:{live.port}"]
    runs = {  # five clients at once (each is a process start)
        "ok": unloc("sensors", "--name", NAME, "--status", "--json", *net),
        "text": unloc("sensors", "--name", NAME, "--status", *net),
        "bad": unloc("sensors", "--name", NAME, "--set", "L1,Q7", *net),
        "gone": unloc("sensors", "--name", "nobody", "--timeout", "1", *net),
        "wrong": unloc("sensors", "--name", NAME, "--timeout", "1", "--prefix", "unloc/other",
                       "--connect", f"tcp/127.0.0.1:{live.port}"),
    }
    t0 = time.monotonic()
    procs = {k: subprocess.Popen(v, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for k, v in runs.items()}
    res = {k: (p.wait(timeout=30), *p.communicate(timeout=10)) for k, p in procs.items()}
    assert time.monotonic() - t0 < 30
    rc, out, err = res["ok"]
    assert rc == 0, err
    status = json.loads(out)["status"]
    assert status["name"] == NAME and sorted(status["sensors_selected"]) == sorted(ALL)
    rc, out, err = res["text"]
    assert rc == 0, err
    lines = out.splitlines()
    assert lines[0].startswith(f"worker {NAME} (model sha256:") and ": running: using " in lines[0], out
    assert {ln.split()[0]: ln.split()[1] for ln in lines[2:2 + len(ALL)]} == dict.fromkeys(ALL, "alive"), out
    rc, out, err = res["bad"]
    assert rc == 2 and "Q7" in err and len(err.strip().splitlines()) == 1, err
    rc, out, err = res["gone"]
    assert rc == 2 and "no worker answered within 1 s" in err, err
    rc, out, err = res["wrong"]
    assert rc == 2 and "unloc/other/worker/w1/sensors" in err, err
    assert query(live.session, sensors_key(PREFIX, NAME), {"op": "get"})["sensors"] == ALL


def _ws_messages(port: int, topics: set[str], timeout_s: float) -> tuple[dict[str, dict], dict[str, bytes]]:
    from websockets.sync.client import connect

    channels: dict[str, dict] = {}
    got: dict[str, bytes] = {}
    deadline = time.monotonic() + timeout_s
    with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:
        sub_ids: dict[int, str] = {}
        while time.monotonic() < deadline and (set(got) < topics):
            try:
                msg = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(msg, str):
                obj = json.loads(msg)
                if obj.get("op") == "advertise":
                    new = []
                    for ch in obj["channels"]:
                        channels[ch["topic"]] = ch
                        if ch["topic"] in topics:
                            sid = len(sub_ids) + 1
                            sub_ids[sid] = ch["topic"]
                            new.append({"id": sid, "channelId": ch["id"]})
                    if new:
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
            elif msg[0] == 0x01:
                sid, _t = struct.unpack_from("<IQ", msg, 1)
                got.setdefault(sub_ids[sid], bytes(msg[13:]))
    return channels, got


def test_live_view_serves_frames_estimates_truth_and_status(live: Live) -> None:
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    want = {"/velodyne_left", "/mono_left", GT_TOPIC, f"/unloc/pose/{NAME}", f"/unloc/estimate/{NAME}",
            f"/unloc/worker/{NAME}/status", f"/unloc/view/error/{NAME}"}
    channels, got = _ws_messages(live.view_port, want, 25.0)
    assert want <= set(channels), sorted(channels)
    assert set(got) == want, sorted(got)
    assert channels["/velodyne_left"]["schemaName"] == "foxglove.PointCloud"
    assert channels["/velodyne_left"]["encoding"] == "protobuf"
    assert channels[f"/unloc/estimate/{NAME}"]["schemaName"] == "unloc.PoseEstimate"
    assert len(PointCloud.FromString(got["/velodyne_left"]).data) == 300 * 22
    assert RawImage.FromString(got["/mono_left"]).encoding == "bayer_rggb8"
    assert PoseInFrame.FromString(got[GT_TOPIC]).frame_id == "map"
    assert PoseInFrame.FromString(got[f"/unloc/pose/{NAME}"]).frame_id == "map"
    schemas.validate("unloc.PoseEstimate", json.loads(got[f"/unloc/estimate/{NAME}"]))
    schemas.validate("unloc.WorkerStatus", json.loads(got[f"/unloc/worker/{NAME}/status"]))
    err = json.loads(got[f"/unloc/view/error/{NAME}"])
    assert err["ground_truth_topic"] == GT_TOPIC and err["translation_error_m"] >= 0
    assert 0 <= err["rotation_error_deg"] <= 180


def test_sigkill_of_a_sensor_leaves_it_out_within_a_second_and_back_on_return(live: Live) -> None:
    live.procs.procs["replay-right"].kill()
    killed = time.monotonic()
    live.procs.procs["replay-right"].wait(timeout=10)
    wait_for(lambda: "velodyne_right" not in live.status()["sensors_alive"], 1.5, "velodyne_right gone")
    ests = live.estimates_after(killed + 1.0, 3, 5.0, "estimates from the rest")
    assert all("velodyne_right" not in {s["sensor"] for s in e["sensors"]} for e in ests)
    assert all({s["sensor"] for s in e["sensors"]} == {"velodyne_left", "mono_left"} for e in ests)
    status = live.status()
    assert status["sensors"]["velodyne_right"]["alive"] is False and status["state"] == "degraded"
    assert "velodyne_right" in status["message"]

    live.start_group("right")
    t = time.monotonic()
    wait_for(lambda: any({s["sensor"] for s in e["sensors"]} == set(ALL) for e in live.tap.since(t)), 20.0,
             "velodyne_right taken back")


def test_no_sensor_alive_publishes_nothing_and_says_so(live: Live) -> None:
    for group in GROUPS:
        live.procs.procs[f"replay-{group}"].kill()
    for group in GROUPS:
        live.procs.procs[f"replay-{group}"].wait(timeout=10)
    time.sleep(1.0)
    t = time.monotonic()
    time.sleep(1.0)
    assert live.tap.since(t) == []
    status = live.status()
    assert status["sensors_alive"] == [] and status["state"] == "idle_no_sensors"
    assert "no selected sensor alive" in status["message"]
    assert live.procs.procs["worker"].poll() is None
    # The status queryable still answers a request in the schema's form.
    reply = live.session.get(status_key(PREFIX, NAME), payload=msgpack.packb({"op": "status"}), timeout=5)
    assert any(r.ok is not None for r in reply)


class _Ring:
    """Stands in for a RingChannel handler: recv returns the queued samples, then raises as when closed."""

    def __init__(self, samples: list[Any], gap_s: float) -> None:
        self.samples, self.gap_s = samples, gap_s

    @property
    def handler(self) -> _Ring:
        return self

    def recv(self) -> Any:
        if not self.samples:
            raise RuntimeError("undeclared")
        time.sleep(self.gap_s)
        return self.samples.pop(0)


@pytest.mark.parametrize("settle_s", [0.0, 1.0])
def test_the_loop_takes_frames_arriving_together_in_one_batch(settle_s: float) -> None:
    """A frame arriving 50 ms after the first one joins its batch when the loop waits to settle."""
    import threading

    from unloc_stream.live.worker import _Inbox

    inbox = _Inbox(settle_s=settle_s)
    first = threading.Thread(target=inbox.pump, args=("mono_left", _Ring(["a"], 0.0)))
    second = threading.Thread(target=inbox.pump, args=("mono_right", _Ring(["b"], 0.05)))
    first.start()
    first.join(timeout=5)
    second.start()
    t0 = time.monotonic()
    batch = inbox.take(timeout_s=5.0)
    waited = time.monotonic() - t0
    second.join(timeout=5)
    if settle_s:
        assert sorted(batch) == ["mono_left", "mono_right"] and waited >= settle_s - 0.01
        assert batch["mono_right"][1] - batch["mono_left"][1] >= 0.04  # each stamped on its arrival
    else:
        assert sorted(batch) == ["mono_left"] and waited < 0.04
        assert sorted(inbox.take(timeout_s=5.0)) == ["mono_right"]


def test_the_view_sends_tf_static_to_a_client_that_subscribes_after_it_went_by(tmp_path: Path) -> None:
    drive = tmp_path / "drive.mcap"
    write_drive(drive, seconds=8.0, sensors=("velodyne_left",), ground_truth=False)
    port, view_port = free_port(), free_port()
    net = ["--prefix", "unloc/latch"]
    with processes(tmp_path) as procs:
        procs.start("view", unloc("view", "--port", str(view_port), *net,
                                  "--listen", f"tcp/127.0.0.1:{port}"))
        wait_for(lambda: not port_is_free("127.0.0.1", port), 30.0, "the view's listener")
        rep = procs.start("replay", unloc("replay", str(drive), "--quiet", *net, "--wait-subscribers", "10",
                                          "--connect", f"tcp/127.0.0.1:{port}"))
        time.sleep(3.0)  # /tf_static went out at the start; the client connects well after it
        assert rep.poll() is None, procs.stderr("replay")
        started = time.monotonic()
        _channels, got = _ws_messages(view_port, {"/tf_static", "/velodyne_left"}, 4.0)
        assert "/tf_static" in got and time.monotonic() - started < 4.0, procs.stderr("view")
        assert rep.poll() is None  # it came from the view's latch, not from a later pass of the drive


class _FoxgloveClient:
    """A Foxglove WebSocket client that subscribes only when told, recording (topic, log time, bytes)."""

    def __init__(self, stack: contextlib.ExitStack, port: int) -> None:
        from websockets.sync.client import connect

        self.ws = stack.enter_context(
            connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=10))
        self.channels: dict[str, int] = {}
        self.subs: dict[int, str] = {}
        self.got: list[tuple[str, int, bytes]] = []

    def pump(self, until: Callable[[], bool], timeout_s: float) -> None:
        """Read what the server sends until `until()` holds or the time is up."""
        deadline = time.monotonic() + timeout_s
        while not until() and time.monotonic() < deadline:
            try:
                msg = self.ws.recv(timeout=max(0.05, deadline - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(msg, str):
                obj = json.loads(msg)
                if obj.get("op") == "advertise":
                    self.channels.update({ch["topic"]: ch["id"] for ch in obj["channels"]})
            elif msg[0] == 0x01:
                sid, log_time = struct.unpack_from("<IQ", msg, 1)
                self.got.append((self.subs[sid], log_time, bytes(msg[13:])))

    def subscribe(self, topic: str) -> None:
        """Subscribe to an advertised topic."""
        sid = len(self.subs) + 1
        self.subs[sid] = topic
        sub = {"id": sid, "channelId": self.channels[topic]}
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [sub]}))

    def of(self, topic: str) -> list[tuple[int, bytes]]:
        """The (log time, bytes) received on `topic`."""
        return [(t, data) for top, t, data in self.got if top == topic]


def test_the_view_sends_the_newest_message_of_a_topic_once_to_a_client_that_subscribes_later(
        tmp_path: Path) -> None:
    """A topic's first (here only) message reached the view before any client subscribed; a client that
    subscribes gets it once, then the next; a client that subscribes after that gets only the newest."""
    from unloc_stream.live.wire import SchemaInfo, SchemaServer, TopicPublisher

    port, view_port = free_port(), free_port()
    prefix, topic = "unloc/first", "/probe"
    first = (1_700_000_000_000_000_001, b'{"n": 1}')
    second = (1_700_000_000_500_000_002, b'{"n": 2}')
    with processes(tmp_path) as procs:
        procs.start("view", unloc("view", "--port", str(view_port), "--prefix", prefix,
                                  "--listen", f"tcp/127.0.0.1:{port}"))
        wait_for(lambda: not port_is_free("127.0.0.1", port), 30.0, "the view's listener")
        wait_for(lambda: not port_is_free("127.0.0.1", view_port), 30.0, "the view's WebSocket server")
        with session(port) as sess, SchemaServer(sess, prefix) as schemas_served, \
                contextlib.ExitStack() as stack:
            info = SchemaInfo(topic, "probe", "json", "jsonschema", b'{"type": "object"}')
            pub = TopicPublisher(sess, prefix, info, schemas_served)
            stack.callback(pub.close)
            wait_for(lambda: pub.matching, 20.0, "the view's subscriber")
            early = _FoxgloveClient(stack, view_port)  # connected, not subscribed, when the message goes by
            pub.put(first[1], first[0])
            early.pump(lambda: topic in early.channels, 10.0)
            assert topic in early.channels, procs.stderr("view")
            time.sleep(0.5)  # the view has kept the message, which went by before any subscription
            early.subscribe(topic)
            early.pump(lambda: bool(early.of(topic)), 5.0)
            assert early.of(topic) == [first], procs.stderr("view")
            pub.put(second[1], second[0])
            early.pump(lambda: len(early.of(topic)) >= 2, 5.0)
            late = _FoxgloveClient(stack, view_port)
            late.pump(lambda: topic in late.channels, 10.0)
            late.subscribe(topic)
            late.pump(lambda: bool(late.of(topic)), 5.0)
            for client in (early, late):  # anything sent twice would come within this time
                client.pump(lambda: False, 1.0)
            assert early.of(topic) == [first, second]
            assert late.of(topic) == [second]
        assert procs.stop("view") == 0
        assert "view: forwarded 2 messages" in procs.stdout("view")


def test_a_frame_left_out_for_its_age_counts_once_as_dropped_stale() -> None:
    """The status's `dropped_stale`: each frame too old for the estimate counts once; a sensor whose
    publisher left (its token went away) is gone, not stale."""
    from types import SimpleNamespace

    from unloc_stream.live.worker import Worker, WorkerOptions

    predictor = SimpleNamespace(sensors=("velodyne_left", "mono_left", "radar"))
    worker = Worker(None, predictor, WorkerOptions("unloc/x", sensors=predictor.sensors, max_age_s=0.05))
    for sensor, arrival in (("velodyne_left", 10.00), ("mono_left", 10.10), ("radar", 10.09)):
        st = worker.states[sensor]
        st.frame, st.frame_ns = sensor, int(arrival * 1e9)
        st.frame_arrival = st.last_arrival = arrival
    assert sorted(worker._gather("mono_left", 10.10)) == ["mono_left", "radar"]
    assert sorted(worker._gather("mono_left", 10.11)) == ["mono_left", "radar"]  # the same old frame again
    assert worker.states["velodyne_left"].dropped_stale == 1
    worker.states["radar"].token = False
    assert sorted(worker._gather("mono_left", 10.12)) == ["mono_left"]
    assert worker.states["radar"].dropped_stale == 0
    lidar = worker.states["velodyne_left"]
    lidar.frame_ns, lidar.frame_arrival = lidar.frame_ns + 1, 10.12  # a new frame arrives in time
    assert sorted(worker._gather("mono_left", 10.13)) == ["mono_left", "velodyne_left"]
    assert worker._gather("mono_left", 10.30) == {"mono_left": "mono_left"}  # and grows old in turn
    assert lidar.dropped_stale == 2


def test_frames_the_inbox_replaced_before_the_first_one_taken_count_as_replaced() -> None:
    """Frames that reached the worker but were replaced by newer ones before its loop took one (its first
    prediction is slow) are `ring_skipped`, not `before_first`, which is for frames sent before the
    worker subscribed."""
    import threading
    from types import SimpleNamespace

    from unloc_stream.live.worker import Worker, WorkerOptions, _Inbox

    def sample(count: int) -> SimpleNamespace:
        times = WireTimes(1_000 + count, 1_000 + count, count, "/velodyne_right", count)
        return SimpleNamespace(timestamp=None, attachment=SimpleNamespace(to_bytes=times.pack))

    inbox = _Inbox(settle_s=0.0)
    pump = threading.Thread(target=inbox.pump, args=("velodyne_right", _Ring([sample(1), sample(2)], 0.0)))
    pump.start()
    pump.join(timeout=5)
    batch = inbox.take(timeout_s=1.0)
    taken, _at, _wall, replaced = batch["velodyne_right"]
    assert replaced == 1
    worker = Worker(None, SimpleNamespace(sensors=("velodyne_left",)), WorkerOptions("unloc/x"))
    assert worker._receive("velodyne_right", taken, 1.0, 1.0, replaced) is False  # not selected: accounted
    summary = worker.transport_summary()["velodyne_right"]
    assert (summary["ring_skipped"], summary["before_first"]) == (1, 0)
    assert worker._receive("velodyne_right", sample(5), 1.1, 1.1, 0) is False  # two replaced in the ring
    summary = worker.transport_summary()["velodyne_right"]
    assert (summary["ring_skipped"], summary["before_first"]) == (3, 0)
    late = Worker(None, SimpleNamespace(sensors=("velodyne_left",)), WorkerOptions("unloc/x"))
    late._receive("velodyne_right", sample(4), 1.0, 1.0, 0)  # subscribed after three were sent
    assert late.transport_summary()["velodyne_right"]["before_first"] == 3


def test_the_status_names_the_sensors_that_send_when_none_of_the_selected_does() -> None:
    """A file of other sensors (a pcd conversion's /lidar to a model of the Oxford LiDARs), or a selection
    that left the live ones out: the status says which sensors the frames come from."""
    from types import SimpleNamespace

    from unloc_stream.live.worker import Worker, WorkerOptions

    worker = Worker(None, SimpleNamespace(sensors=("velodyne_left", "radar")), WorkerOptions("unloc/x"))
    lidar = worker.states["lidar"]
    lidar.frames_in, lidar.last_arrival = 3, 10.0
    worker._update_state(10.05)
    assert worker.state == "idle_no_sensors"
    assert worker.message == ("no selected sensor alive (velodyne_left, radar): publishing nothing; frames "
                              "come from lidar, which it does not use")
    worker._update_state(20.0)  # the lidar frames stopped too
    assert worker.message == "no selected sensor alive (velodyne_left, radar): publishing nothing"


def test_the_view_keeps_a_new_topic_s_messages_for_its_first_subscriber() -> None:
    """Until a topic's first subscription (within YOUNG_S of its first message) every message is kept, so a
    client connected when the channel appeared misses none; afterwards only the newest."""
    from unloc_stream.live import view as view_mod
    from unloc_stream.live.foxglove_ws import FoxgloveServer

    view = view_mod.LiveView(None, "unloc/k", port=0)
    view.server = FoxgloveServer("127.0.0.1", 0).start()
    try:
        for n in range(3):
            view._publish("/tf", 1, b"%d" % n, n)
            view._publish("/old", 2, b"%d" % n, n)
        view._young["/old"] -= view_mod.YOUNG_S + 0.1  # as if its first message came long ago
        view._publish("/old", 2, b"3", 3)
        assert view.kept("/tf") == [(b"0", 0), (b"1", 1), (b"2", 2)]
        assert view.kept("/tf") == [(b"2", 2)]  # the first subscription settled it
        view._publish("/tf", 1, b"4", 4)
        assert view.kept("/tf") == [(b"4", 4)]
        assert view.kept("/old") == [(b"3", 3)]
    finally:
        view.server.stop()
