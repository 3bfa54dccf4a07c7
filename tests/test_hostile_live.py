"""Hostile input on the live path, between real processes: bad attachments, a stalled recorder, a second
worker of one name, a wrong schema announced first, a killed pipeline, SIGHUP.

One worker (a tiny random-weight checkpoint), one recorder and one looping replay of the left LiDAR and
the camera serve the tests that share `net`; the test process is the hub of the loopback peer network
and plays the hostile peer. Every wait is bounded and every process is killed at the end.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from live_helpers import REPO, Procs, processes, query, session, tiny_checkpoint, unloc, wait_for, write_drive

from unloc_stream.live.config import free_port, port_is_free
from unloc_stream.live.recorder import LOSS_METADATA, recorder_token_key
from unloc_stream.live.wire import SchemaServer, WireTimes, local_schema, schema_key
from unloc_stream.live.worker import status_key, worker_token_key
from unloc_stream.mcap import schemas
from unloc_stream.mcap.reader import McapReader

PREFIX = "unloc/hostile"
NAME = "w1"
SENSORS = ("velodyne_left", "velodyne_right", "mono_left")


class Net:
    """The running system of this module."""

    def __init__(self, procs: Procs, port: int, sess: Any, tmp: Path, ckpt: Path) -> None:
        self.procs, self.port, self.session, self.tmp, self.ckpt = procs, port, sess, tmp, ckpt
        self.out = tmp / "rec.mcap"
        self.record_summary = tmp / "record.json"
        self.mono_right = False

    def status(self) -> dict[str, Any]:
        """The worker's status through its queryable."""
        return query(self.session, status_key(PREFIX, NAME), {"op": "status"})


@pytest.fixture(scope="module")
def net(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Net]:
    tmp = tmp_path_factory.mktemp("hostile")
    ckpt = tiny_checkpoint(tmp / "tiny.pt", SENSORS)
    drive = tmp / "drive.mcap"
    write_drive(drive, seconds=2.0, sensors=("velodyne_left", "mono_left"))
    port = free_port()
    with processes(tmp) as procs, session(port, listen=True) as sess:
        state = Net(procs, port, sess, tmp, ckpt)
        hub = ["--prefix", PREFIX, "--connect", f"tcp/127.0.0.1:{port}"]
        procs.start("record", unloc("record", str(state.out), "--quiet", "--summary-json",
                                    str(state.record_summary), *hub))
        procs.start("worker", unloc("localize", "--model", str(ckpt), "--name", NAME, *hub))
        for key in (recorder_token_key(PREFIX, "recorder"), worker_token_key(PREFIX, NAME)):
            wait_for(lambda k=key: any(r.ok is not None for r in sess.liveliness().get(k, timeout=0.3)),
                     90.0, f"the token {key}")
        procs.start("replay", unloc("replay", str(drive), "--loop", "--quiet", "--wait-subscribers", "0",
                                    *hub))
        wait_for(lambda: state.status()["estimates_published"] > 0, 60.0, "the first estimate")
        yield state


def _point_cloud_bytes() -> bytes:
    from unloc_stream.mcap import foxglove_msgs as fm
    pts = np.zeros(50, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"),
                              ("ring", "<u2"), ("time", "<f4")])
    pts["x"] = np.linspace(1, 20, 50)
    return fm.point_cloud(pts, 1, "velodyne_right").SerializeToString()


HOSTILE_ATTACHMENTS = {
    "log_time inf": {"log_time": float("inf"), "topic": "/velodyne_right", "count": 1},
    "log_time nan": {"log_time": float("nan"), "topic": "/velodyne_right"},
    "log_time 2^64-1": {"log_time": 2**64 - 1, "topic": "/velodyne_right"},
    "log_time a float": {"log_time": 1.5, "topic": "/velodyne_right"},
    "log_time a string": {"log_time": "5", "topic": "/velodyne_right"},
    "log_time a bool": {"log_time": True, "topic": "/velodyne_right"},
    "publish_time -1": {"log_time": 5, "publish_time": -1, "topic": "/velodyne_right"},
    "count 2^64-1": {"log_time": 5, "topic": "/velodyne_right", "count": 2**64 - 1},
    "count 0": {"log_time": 5, "topic": "/velodyne_right", "count": 0},
    "sequence 2^32": {"log_time": 5, "topic": "/velodyne_right", "sequence": 2**32},
    "topic a number": {"log_time": 5, "topic": 5},
    "topic of 600 characters": {"log_time": 5, "topic": "/" + "x" * 599},
    "nested map": {"log_time": {"a": [1, 2]}, "topic": "/velodyne_right"},
}


@pytest.mark.parametrize("name", list(HOSTILE_ATTACHMENTS))
def test_an_attachment_field_out_of_range_is_a_value_error_naming_it(name: str) -> None:
    raw = msgpack.packb(HOSTILE_ATTACHMENTS[name])
    field = name.split()[0]
    with pytest.raises(ValueError, match=field if field != "nested" else "log_time"):
        WireTimes.unpack(raw)


def test_an_oversized_attachment_is_refused_unread() -> None:
    raw = msgpack.packb({"log_time": 5, "topic": "/radar", "pad": b"\0" * 5000})
    with pytest.raises(ValueError, match=r"attachment of 50\d\d bytes \(at most 1024\)"):
        WireTimes.unpack(raw)
    assert WireTimes.unpack(msgpack.packb({"log_time": 2**63 - 1, "topic": "/radar", "count": 2**63 - 1})) \
        == WireTimes(2**63 - 1, 2**63 - 1, 0, "/radar", 2**63 - 1)


def test_hostile_attachments_stop_neither_the_worker_nor_the_recorder(net: Net) -> None:
    """Every hostile attachment (`log_time: inf` made both exit 1 before) is counted; a publisher count
    that jumps to 2^63-1 and back is a restart, not 2^63 skipped frames that broke every status reply."""
    key = f"{PREFIX}/velodyne_right"
    enc = "application/protobuf;foxglove.PointCloud"
    data = _point_cloud_bytes()
    with SchemaServer(net.session, PREFIX) as served:  # the test session is /velodyne_right's publisher
        served.add(local_schema("/velodyne_right", "foxglove.PointCloud"))
        before = net.status()["sensors"]["velodyne_right"]["bad_payloads"]
        for attachment in HOSTILE_ATTACHMENTS.values():
            net.session.put(key, data, encoding=enc, attachment=msgpack.packb(attachment),
                            timestamp=net.session.new_timestamp())
            time.sleep(0.1)  # the worker keeps a sensor's newest sample only
        for count in (2**63 - 1, 1, 2**63 - 1, 2, 2**63 - 1):
            times = WireTimes(10**18 + count % 1000, 10**18, 0, "/velodyne_right", count)
            net.session.put(key, data, encoding=enc, attachment=times.pack(),
                            timestamp=net.session.new_timestamp())
            time.sleep(0.1)
        wait_for(lambda: net.status()["sensors"]["velodyne_right"]["bad_payloads"] >= before + 5, 10.0,
                 "the hostile attachments counted")
    status = net.status()  # msgpack packs it: no counter grew past 2^64
    schemas.validate("unloc.WorkerStatus", status)
    assert status["predictions_skipped"] < 10**6
    assert net.procs.procs["worker"].poll() is None, net.procs.stderr("worker")
    assert net.procs.procs["record"].poll() is None, net.procs.stderr("record")
    assert "Traceback" not in net.procs.stderr("worker") + net.procs.stderr("record")
    assert "bad payload on /velodyne_right" in net.procs.stderr("worker")
    assert "out of range" in net.procs.stderr("record")


def test_a_second_worker_of_the_same_name_refuses_to_start(net: Net) -> None:
    hub = ["--prefix", PREFIX, "--connect", f"tcp/127.0.0.1:{net.port}"]
    second = net.procs.start("worker2", unloc("localize", "--model", str(net.ckpt), "--name", NAME, *hub))
    assert second.wait(timeout=90) == 2
    err = net.procs.stderr("worker2").strip().splitlines()
    refusal = [ln for ln in err if "error" in ln]
    assert refusal == [f"unloc localize: error: worker '{NAME}' already runs under {PREFIX}/ (its liveliness "
                       f"token {PREFIX}/worker/{NAME} is held): not started; stop that one or give this "
                       f"one another --name"], err
    assert not any("ready under" in ln for ln in err), err
    assert net.status()["name"] == NAME and net.procs.procs["worker"].poll() is None


def test_a_wrong_schema_announced_before_the_replay_is_refused(net: Net) -> None:
    """A peer announces /mono_right under the right schema name with junk schema bytes (and serves it)
    before the real publisher starts: the recorder writes the topic with its publisher's schema."""
    from unloc_stream.live.wire import SchemaInfo

    drive = net.tmp / "right.mcap"
    write_drive(drive, seconds=0.5, sensors=("mono_right",), ground_truth=False, extra_topics=False)
    junk = SchemaInfo("/mono_right", "foxglove.RawImage", "protobuf", "protobuf", b"\x0a\x05junk!")
    with session(net.port) as hostile, SchemaServer(hostile, PREFIX) as fake:
        fake.add(junk)  # put now, and served to whoever asks
        time.sleep(0.5)
        hostile.put(schema_key(PREFIX, "/mono_right"), junk.pack(), timestamp=hostile.new_timestamp())
        time.sleep(0.5)
        rep = net.procs.start("replay-right", unloc(
            "replay", str(drive), "--quiet", "--wait-subscribers", "5", "--prefix", PREFIX,
            "--connect", f"tcp/127.0.0.1:{net.port}"))
        assert rep.wait(timeout=30) == 0, net.procs.stderr("replay-right")
        wait_for(lambda: "refused the schema 'foxglove.RawImage' (protobuf) announced for /mono_right"
                 in net.procs.stderr("record"), 10.0, "the recorder's refusal")
    net.mono_right = True  # checked in the file by the last test


def test_a_recorder_stopped_for_seconds_reports_every_lost_message(tmp_path: Path) -> None:
    """SIGSTOP of the recorder while a replay sends (no shared memory, the link given up after 0.3 s of
    blocking instead of 5 s): what never arrived is counted per topic from the publishers' counts, in the
    summary, on stderr and in the file's metadata, so written + lost = sent."""
    import live_helpers

    drive = tmp_path / "drive.mcap"
    cloud = live_helpers._cloud
    try:
        live_helpers._cloud = lambda rng, n: cloud(rng, 15000)
        write_drive(drive, seconds=5.0, sensors=("velodyne_left", "mono_left"), ground_truth=False)
    finally:
        live_helpers._cloud = cloud
    config = tmp_path / "impatient.json5"
    config.write_text("{transport: {link: {tx: {queue: {congestion_control: {block: "
                      "{wait_before_close: 300000}}}}}}}")
    out, port = tmp_path / "rec.mcap", free_port()
    rec_json, rep_json = tmp_path / "rec.json", tmp_path / "rep.json"
    with processes(tmp_path) as procs:
        rec = procs.start("record", unloc("record", str(out), "--quiet", "--summary-json", str(rec_json),
                                          "--prefix", "unloc/stall", "--listen", f"tcp/127.0.0.1:{port}"))
        wait_for(lambda: not port_is_free("127.0.0.1", port), 30.0, "the recorder's listener")
        rep = procs.start("replay", unloc(
            "replay", str(drive), "--quiet", "--summary-json", str(rep_json), "--prefix", "unloc/stall",
            "--no-shm", "--zenoh-config", str(config), "--connect", f"tcp/127.0.0.1:{port}",
            "--wait-for", recorder_token_key("unloc/stall", "recorder")))
        time.sleep(1.5)
        rec.send_signal(signal.SIGSTOP)
        time.sleep(2.5)
        rec.send_signal(signal.SIGCONT)
        assert rep.wait(timeout=60) == 0, procs.stderr("replay")
        time.sleep(1.0)
        assert procs.stop("record", signal.SIGINT) == 0, procs.stderr("record")
        err = procs.stderr("record")
    sent = json.loads(rep_json.read_text())["per_topic"]
    summary = json.loads(rec_json.read_text())
    assert summary["lost"].get("/velodyne_left", 0) > 0, (summary, err)
    for topic in ("/velodyne_left", "/mono_left"):
        assert summary["per_topic"][topic] + summary["lost"].get(topic, 0) == sent[topic], (topic, summary)
    assert "message(s) on /velodyne_left lost before they reached the recorder" in err
    with McapReader(out) as reader:
        meta = {m.name: m.data for m in reader.metadata()}
        written = {c.topic: c.count for c in reader.channels()}
    loss = meta[LOSS_METADATA]
    assert int(loss["lost_total"]) == sum(summary["lost"].values())
    left = json.loads(loss["/velodyne_left"])
    assert left["lost"] == summary["lost"]["/velodyne_left"] and left["written"] == written["/velodyne_left"]


def _children(pid: int) -> list[int]:
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _gone(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] in "ZX"
    except OSError:
        return True


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGHUP], ids=["SIGKILL", "SIGHUP"])
def test_the_pipelines_children_end_with_it(net: Net, sig: int) -> None:
    """`unloc pipeline` killed (its recorder and worker went on running before): they stop within
    seconds; on SIGHUP the pipeline itself stops them as on Ctrl-C and leaves no output."""
    drive = net.tmp / "long.mcap"
    if not drive.exists():
        write_drive(drive, seconds=30.0, sensors=("velodyne_left",), ground_truth=False)
    out = net.tmp / f"pipe-{int(sig)}.mcap"
    pipe = net.procs.start(f"pipeline-{int(sig)}", unloc(
        "pipeline", str(drive), "--model", str(net.ckpt), "-o", str(out), "--prefix",
        f"unloc/pipe{int(sig)}"))
    wait_for(lambda: "both up after" in net.procs.stderr(f"pipeline-{int(sig)}") or pipe.poll() is not None,
             90.0, "the pipeline's recorder and worker")
    kids = wait_for(lambda: (lambda c: c if len(c) >= 3 else None)(_children(pipe.pid)), 20.0,
                    "the pipeline's three children")
    pipe.send_signal(sig)
    pipe.wait(timeout=30)
    try:
        wait_for(lambda: all(_gone(k) for k in kids), 20.0, "the children to end")
    finally:
        for k in kids:
            if not _gone(k):
                os.kill(k, signal.SIGKILL)
    if sig == signal.SIGHUP:
        assert pipe.returncode == 130, net.procs.stderr(f"pipeline-{int(sig)}")
        assert not out.exists() and not Path(f"{out}.partial").exists()


def test_the_view_accepts_only_local_origins_and_the_foxglove_app(tmp_path: Path) -> None:
    """Any web page could read the live stream (a browser lets a page open a local WebSocket and says
    which page it is in the Origin header). Also: an estimate that is no unloc.PoseEstimate does not stop
    the view."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    def opens(port: int, origin: str | None) -> bool:
        try:
            with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.websocket.v1"], origin=origin,
                         open_timeout=10) as ws:
                return json.loads(ws.recv(timeout=10))["op"] == "serverInfo"
        except InvalidStatus as exc:
            assert exc.response.status_code == 403
            return False

    port, view_port, wide_port = free_port(), free_port(), free_port()
    with processes(tmp_path) as procs:
        procs.start("view", unloc("view", "--port", str(view_port), "--prefix", "unloc/origin",
                                  "--listen", f"tcp/127.0.0.1:{port}"))
        procs.start("wide", unloc("view", "--port", str(wide_port), "--prefix", "unloc/origin",
                                  "--allow-origin", "https://evil.example", "--connect",
                                  f"tcp/127.0.0.1:{port}"))
        for p in (view_port, wide_port):
            wait_for(lambda p=p: not port_is_free("127.0.0.1", p), 30.0, "the view's WebSocket")
        assert not opens(view_port, "https://evil.example")
        assert not opens(view_port, "http://localhost.evil.example")
        assert not opens(view_port, "null")
        for origin in (None, "http://localhost:3000", "http://127.0.0.1:8080", "https://app.foxglove.dev"):
            assert opens(view_port, origin), origin
        assert opens(wide_port, "https://evil.example")
        with session(port) as sess, SchemaServer(sess, "unloc/origin") as served:
            served.add(local_schema("/unloc/estimate/x", "unloc.PoseEstimate"))
            time.sleep(0.5)
            for payload in (b'{"timestamp_ns": 5, "sensors": [7]}', b"[1, 2]", b"{" * 5000):
                sess.put("unloc/origin/unloc/estimate/x", payload,
                         encoding="application/json;unloc.PoseEstimate",
                         attachment=WireTimes(5, 5, 0, "/unloc/estimate/x", 1).pack(),
                         timestamp=sess.new_timestamp())
            time.sleep(1.0)
        assert procs.procs["view"].poll() is None, procs.stderr("view")
        assert procs.stop("view") == 0
        out = procs.stdout("view")
    assert ("refused 3 connection(s) from other origins (https://evil.example, "
            "http://localhost.evil.example, null; --allow-origin accepts one)") in out, out
    assert "1 malformed message(s) not shown" in out


@pytest.mark.parametrize("answer, why", [
    (b"\xc1", "the answer is not msgpack (FormatError)"),
    (msgpack.packb([1, 2]), "the answer is not a msgpack map"),
    (msgpack.packb({"name": "w9", "sensors": {"radar": {"frames_in": "lots"}}}), "unloc.WorkerStatus"),
], ids=["not msgpack", "not a map", "not a WorkerStatus"])
def test_unloc_sensors_says_in_one_line_that_a_peers_answer_is_malformed(net: Net, answer: bytes,
                                                                          why: str) -> None:
    """A peer answering on a worker's status key (printing the answer raised KeyError before)."""
    import zenoh

    key = status_key(PREFIX, "w9")
    queryable = net.session.declare_queryable(key, zenoh.handlers.Callback(lambda q: q.reply(key, answer)))
    try:
        proc = subprocess.run(unloc("sensors", "--name", "w9", "--status", "--prefix", PREFIX, "--connect",
                                    f"tcp/127.0.0.1:{net.port}", "--timeout", "5"),
                              capture_output=True, text=True, timeout=60, cwd=REPO)
    finally:
        queryable.undeclare()
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and why in lines[0], proc.stderr
    assert lines[0].startswith("unloc sensors: error: ")


def test_the_recorder_finishes_its_file_on_sighup(net: Net) -> None:
    """Last of the module: SIGHUP (the terminal closed) finishes the recording as SIGINT does; the file
    holds the hostile session's valid /velodyne_right frames, not its hostile ones, and /mono_right
    with its publisher's schema, not the one announced first."""
    assert net.procs.stop("record", signal.SIGHUP) == 0, net.procs.stderr("record")
    assert net.out.is_file() and not Path(f"{net.out}.partial").exists()
    summary = json.loads(net.record_summary.read_text())
    assert summary["bad_attachments"] >= len(HOSTILE_ATTACHMENTS)
    with McapReader(net.out) as reader:
        topics = reader.topics()
        right = [m for m in reader.messages(["/velodyne_right"])]
    assert len(right) == 5 and all(0 <= m.log_time_ns < 2**63 for m in right)
    if getattr(net, "mono_right", False):
        real = local_schema("/mono_right", "foxglove.RawImage")
        assert topics["/mono_right"].schema_data == real.schema_data
        assert any("/mono_right" in line for line in summary["schemas_refused"])
