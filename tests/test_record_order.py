"""A recording keeps the replayed file's metadata and attachments, and its chunks hold log times in order
even when messages arrive out of order (an estimate comes after newer frames)."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

from live_helpers import T0, processes, session, unloc, wait_for, write_drive
from mcap_chunks import chunks
from ros_tools import tool

from unloc_stream.live.config import free_port
from unloc_stream.live.log_order import LogTimeOrder
from unloc_stream.live.recorder import LOSS_METADATA, recorder_token_key
from unloc_stream.mcap.reader import McapReader
from unloc_stream.mcap.writer import McapWriter

PREFIX = "unloc/order"


def doctor_codes(path: Path) -> set[str]:
    """The finding codes of `pymcap-cli doctor --strict-message-order` (which must pass)."""
    argv = [tool("pymcap-cli"), "doctor", "--strict-message-order", "--format", "jsonl", str(path)]
    run = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    codes = {json.loads(line).get("code", "") for line in run.stdout.splitlines() if line.startswith("{")}
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    return codes


def test_the_hold_releases_the_earliest_log_time_once_it_has_waited() -> None:
    order = LogTimeOrder(hold_s=1.0)
    order.push(30, "c", now=0.0)
    order.push(10, "a", now=0.5)
    order.push(20, "b", now=0.9)
    assert order.due(now=1.2) == []  # the earliest (a) has waited 0.7 s only
    assert order.due(now=1.5) == ["a"]  # b has waited 0.6 s: c waits behind it
    order.push(5, "late", now=1.6)  # after a was written: the writer starts a chunk for it
    assert order.due(now=2.0) == []
    assert order.due(now=2.6) == ["late", "b", "c"] and len(order) == 0
    order.push(7, "x", now=3.0)
    order.push(6, "y", now=3.0)
    assert order.drain() == ["y", "x"] and len(order) == 0


def test_a_message_earlier_than_its_chunk_starts_a_new_chunk(tmp_path: Path) -> None:
    path = tmp_path / "ooo.mcap"
    times = [5, 3, 9, 1, 2]
    with McapWriter(path, flush_interval_s=None, ordered_chunks=True) as w:
        for t in times:
            w.write_raw("/a", "a", "json", "", b"", b"{}", t, t, 0)
    assert len(chunks(path)) == 3
    with McapReader(path) as r:
        assert sorted(m.log_time_ns for m in r.messages()) == sorted(times)
    assert "NON_MONOTONIC_LOG_TIME" not in doctor_codes(path)


def test_a_recording_keeps_the_file_s_records_and_writes_late_messages_in_order(tmp_path: Path) -> None:
    from unloc_stream.live.wire import SchemaServer, TopicPublisher, local_schema
    from unloc_stream.mcap import foxglove_msgs as fm

    src, out = tmp_path / "drive.mcap", tmp_path / "rec.mcap"
    write_drive(src, seconds=2.0, file_records=True)
    port = free_port()
    net = ["--prefix", PREFIX]
    late = 0
    with processes(tmp_path) as procs, session(port, listen=True) as sess:
        procs.start("record", unloc("record", str(out), "--quiet", *net,
                                    "--connect", f"tcp/127.0.0.1:{port}"))
        wait_for(lambda: any(r.ok is not None for r in sess.liveliness().get(
            recorder_token_key(PREFIX, "recorder"), timeout=0.3)), 30.0, "the recorder's token")
        with SchemaServer(sess, PREFIX) as schemas:
            pub = TopicPublisher(sess, PREFIX, local_schema("/estimate", "foxglove.PoseInFrame"), schemas)
            rep = procs.start("replay", unloc("replay", str(src), "--quiet", *net, "--wait-subscribers", "20",
                                              "--connect", f"tcp/127.0.0.1:{port}"))
            wait_for(lambda: rep.poll() is not None or any(
                r.ok is not None for r in sess.liveliness().get(f"{PREFIX}/velodyne_left", timeout=0.3)),
                30.0, "the replay's publishers")
            start = time.monotonic()
            while rep.poll() is None and late < 40:  # an estimate 300 ms behind the drive, at 10 Hz
                t = T0 + int((time.monotonic() - start - 0.3) * 1e9)
                if t > T0:
                    pose = fm.pose_in_frame(t, "world", (1.0, 2.0, 0.0), (0, 0, 0, 1))
                    pub.put(pose.SerializeToString(), t)
                    late += 1
                time.sleep(0.1)
            assert rep.wait(timeout=30) == 0, procs.stderr("replay")
            pub.close()
        time.sleep(0.5)
        assert procs.stop("record", signal.SIGTERM) == 0, procs.stderr("record")
    with McapReader(src) as a, McapReader(out) as b:
        assert [(m.name, m.data) for m in b.metadata() if m.name != LOSS_METADATA] == [
            (m.name, m.data) for m in a.metadata()]
        assert [(x.name, x.media_type, x.log_time_ns, x.create_time_ns) for x in b.attachments()] == [
            (x.name, x.media_type, x.log_time_ns, x.create_time_ns) for x in a.attachments()]
        assert b.attachment("calib/mono_left.txt") == a.attachment("calib/mono_left.txt")
        assert b.topics()["/estimate"].count == late >= 10
    assert "NON_MONOTONIC_LOG_TIME" not in doctor_codes(out)
    assert len(chunks(out)) <= 6  # held for order: not a chunk per late estimate
