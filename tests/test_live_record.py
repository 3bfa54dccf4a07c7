"""Replay -> Zenoh -> record between real processes: bytes and times unchanged, crash safety, bad input."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import pytest
from live_helpers import (
    T0,
    processes,
    session,
    tiny_checkpoint,
    unloc,
    wait_for,
    write_drive,
    write_no_sensor_file,
)
from mcap_chunks import chunks, zstd_at

from unloc_stream.cli.main import main
from unloc_stream.errors import UnlocError
from unloc_stream.live.config import free_port
from unloc_stream.live.recorder import RECORD_ZSTD_LEVEL, recorder_token_key
from unloc_stream.mcap.reader import McapReader

PREFIX = "unloc/test"


def _messages(path: Path, tolerate: bool = False) -> dict[str, list[tuple[int, int, int, bytes]]]:
    out: dict[str, list[tuple[int, int, int, bytes]]] = {}
    with McapReader(path, tolerate_damage=tolerate) as r:
        for m in r.messages():
            out.setdefault(m.topic, []).append((m.log_time_ns, m.publish_time_ns, m.sequence, m.data))
    return out


def _schemas(path: Path) -> dict[str, tuple[str, str, str, bytes]]:
    with McapReader(path) as r:
        return {t: (i.schema_name, i.schema_encoding, i.message_encoding, i.schema_data)
                for t, i in r.topics().items()}


def _token_up(port: int, key: str) -> bool:
    with session(port) as s:
        return wait_for(lambda: any(r.ok is not None for r in s.liveliness().get(key, timeout=0.3)),
                        15.0, f"liveliness token {key}")


@pytest.mark.parametrize("preload", [False, True], ids=["streamed", "preloaded, idle-priority writer"])
def test_replay_to_record_keeps_bytes_times_and_schemas(tmp_path: Path, preload: bool) -> None:
    """Also: the recorder writes at normal priority unless `--idle-priority` (with the preloaded replay)."""
    src = tmp_path / "drive.mcap"
    counts = write_drive(src, seconds=1.0)
    out = tmp_path / "rec.mcap"
    port = free_port()
    net = ["--prefix", PREFIX]
    with processes(tmp_path) as procs:
        summary = tmp_path / "record.json"
        procs.start("record", unloc("record", str(out), "--quiet", "--summary-json", str(summary),
                                    *(["--idle-priority"] if preload else []), *net,
                                    "--listen", f"tcp/127.0.0.1:{port}"))
        _token_up(port, recorder_token_key(PREFIX, "recorder"))
        rep = procs.start("replay", unloc("replay", str(src), "--fast", "--quiet", *net,
                                          *(["--preload"] if preload else []),
                                          "--wait-subscribers", "20",
                                          "--wait-for", recorder_token_key(PREFIX, "recorder"),
                                          "--connect", f"tcp/127.0.0.1:{port}"))
        assert rep.wait(timeout=30) == 0, procs.stderr("replay")
        time.sleep(1.0)
        assert procs.stop("record", signal.SIGTERM) == 0, procs.stderr("record")
    assert out.is_file() and not (tmp_path / "rec.mcap.partial").exists()
    writer = json.loads(summary.read_text())["writer"]
    assert writer.startswith("idle priority") if preload else writer == "normal priority"
    source, recorded = _messages(src), _messages(out)
    assert {t: len(v) for t, v in source.items()} == counts
    assert set(recorded) == set(source)
    for topic, msgs in source.items():
        assert sorted(recorded[topic]) == sorted(msgs), topic
    assert _schemas(out) == _schemas(src)
    found = chunks(out)
    assert found and all(zstd_at(c, RECORD_ZSTD_LEVEL) for c in found)


def _record_joining_late(tmp_path: Path, src: Path, out: Path, wait_s: str, join_after_s: float) -> str:
    """A replay listening with `--wait-subscribers wait_s`, a recorder joining it `join_after_s` later;
    the replay's stderr once both have finished."""
    port = free_port()
    net = ["--prefix", PREFIX]
    with processes(tmp_path) as procs:
        rep = procs.start("replay", unloc("replay", str(src), "--quiet", *net, "--wait-subscribers", wait_s,
                                          "--listen", f"tcp/127.0.0.1:{port}"))
        time.sleep(join_after_s)
        assert rep.poll() is None, procs.stderr("replay")
        procs.start("record", unloc("record", str(out), "--quiet", *net,
                                    "--connect", f"tcp/127.0.0.1:{port}"))
        assert rep.wait(timeout=60) == 0, procs.stderr("replay")
        time.sleep(1.0)
        assert procs.stop("record", signal.SIGTERM) == 0, procs.stderr("record")
        return procs.stderr("replay")


def test_a_recorder_started_after_the_replay_still_gets_tf_static_once(tmp_path: Path) -> None:
    src = tmp_path / "drive.mcap"
    write_drive(src, seconds=6.0, sensors=("velodyne_left", "velodyne_right"), ground_truth=False)
    out = tmp_path / "rec.mcap"
    # The replay paces at its recorded rate and publishes /tf_static first, with no one there.
    _record_joining_late(tmp_path, src, out, "0.2", 2.0)
    source, recorded = _messages(src), _messages(out)
    assert sorted(recorded["/tf_static"]) == sorted(source["/tf_static"])  # each once, bytes and times kept
    # The sensor frames published before the recorder joined are not latched: only the later ones arrive.
    assert 0 < len(recorded["/velodyne_left"]) < len(source["/velodyne_left"])


def test_the_replay_waits_for_a_subscriber_on_every_topic_and_names_those_without(tmp_path: Path) -> None:
    src = tmp_path / "drive.mcap"
    counts = write_drive(src, seconds=1.0, sensors=("velodyne_left", "radar"), ground_truth=False)
    out = tmp_path / "rec.mcap"
    # Nobody is there when the replay starts; the recorder joins 1.5 s later and still gets everything.
    assert "no subscriber" not in _record_joining_late(tmp_path, src, out, "30", 1.5)
    assert {t: len(v) for t, v in _messages(out).items()} == counts
    port, net = free_port(), ["--prefix", PREFIX]
    # A subscriber on one topic only: the replay waits its time, then says which topics nobody took.
    with processes(tmp_path) as procs:
        with session(port, listen=True) as s:
            sub = s.declare_subscriber(f"{PREFIX}/radar", lambda _sample: None)
            started = time.monotonic()
            rep = procs.start("replay", unloc("replay", str(src), "--fast", "--quiet", *net,
                                              "--wait-subscribers", "1",
                                              "--connect", f"tcp/127.0.0.1:{port}"))
            assert rep.wait(timeout=30) == 0, procs.stderr("replay")
            sub.undeclare()
        assert time.monotonic() - started >= 1.0
        said = [line for line in procs.stderr("replay").splitlines() if "no subscriber for" in line]
        assert len(said) == 1 and said[0].endswith("within 1 s; publishing anyway")
        assert "/velodyne_left" in said[0] and "/radar" not in said[0]


def test_sigkill_of_recorder_leaves_file_readable_to_its_last_second(tmp_path: Path) -> None:
    src = tmp_path / "drive.mcap"
    write_drive(src, seconds=4.0, sensors=("velodyne_left",), extra_topics=False)
    out = tmp_path / "rec.mcap"
    port = free_port()
    net = ["--prefix", PREFIX]
    with processes(tmp_path) as procs:
        rec = procs.start("record", unloc("record", str(out), "--quiet", *net,
                                          "--listen", f"tcp/127.0.0.1:{port}"))
        _token_up(port, recorder_token_key(PREFIX, "recorder"))
        procs.start("replay", unloc("replay", str(src), "--quiet", *net,
                                    "--connect", f"tcp/127.0.0.1:{port}"))
        wait_for(lambda: "replay" in procs.procs and (tmp_path / "rec.mcap.partial").stat().st_size > 4096,
                 20.0, "the recorder to flush its first chunk")
        flushed_at = time.monotonic()
        time.sleep(1.6)
        rec.kill()
        rec.wait(timeout=10)
        elapsed = time.monotonic() - flushed_at
    partial = tmp_path / "rec.mcap.partial"
    assert not out.exists() and partial.is_file()
    got = _messages(partial, tolerate=True)
    source = _messages(src)
    lidar = got["/velodyne_left"]
    # Everything more than a second before the kill is on disk (the writer flushes every second).
    assert lidar[-1][0] - T0 >= (elapsed - 1.2) * 1e9
    assert len(lidar) >= 10
    assert lidar == source["/velodyne_left"][:len(lidar)]
    assert got["/ground_truth/velodyne_left"] == source["/ground_truth/velodyne_left"][:len(
        got["/ground_truth/velodyne_left"])]
    # The partial file replays up to its damage, which the replay names in one line.
    res = subprocess.run(unloc("replay", str(partial), "--fast", *net, "--wait-subscribers", "0",
                               "--listen", f"tcp/127.0.0.1:{free_port()}"), capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stderr
    said = [line for line in res.stderr.splitlines() if "its writer did not finish" in line]
    assert len(said) == 1 and "rec.mcap.partial" in said[0], res.stderr
    summary = json.loads(res.stdout.strip().splitlines()[-1])["replay"]
    assert summary["per_topic"]["/velodyne_left"] == len(lidar)
    # Above the JSON line, the same figures for a reader.
    assert res.stdout.splitlines()[-2].startswith(f"replay {partial}: {summary['messages']} messages (")
    # The crashed recording is its only copy: a new recorder of the same file does not replace it unasked.
    kept = partial.read_bytes()
    again = [*unloc("record", str(out), "--quiet", "--duration", "0.3", *net), "--listen",
             f"tcp/127.0.0.1:{free_port()}"]
    res = subprocess.run(again, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "rec.mcap.partial: left by a writer that did not finish" in res.stderr
    assert partial.read_bytes() == kept and not out.exists()
    res = subprocess.run([*again, "--force"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert out.is_file() and not partial.exists()
    res = subprocess.run(again, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "rec.mcap: exists (use --force to replace it)" in res.stderr


def test_replay_without_sensor_topics_is_one_line_error(tmp_path: Path) -> None:
    src = tmp_path / "gt_only.mcap"
    write_no_sensor_file(src)
    port = free_port()
    res = subprocess.run(unloc("replay", str(src), "--listen", f"tcp/127.0.0.1:{port}"), capture_output=True,
                         text=True, timeout=30)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "gt_only.mcap: no sensor topics" in lines[0], res.stderr


def test_a_truncated_file_is_refused_before_anything_is_published(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "drive.mcap"
    write_drive(src, seconds=0.2, sensors=("velodyne_left",), extra_topics=False)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(src.read_bytes()[:-30])
    assert main(["replay", str(cut), "--quiet", "--listen", f"tcp/127.0.0.1:{free_port()}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cut.mcap: no closing magic: the file was not finished" in err[0], err
    assert "`unloc info" in err[0]


@pytest.mark.parametrize("argv, message", [
    (["--topics", "/nope"], "no channel '/nope'"),
    (["--rate", "0"], "--rate 0.0: must be > 0"),
    (["--prefix", "a/**"], "wildcard"),
])
def test_replay_bad_arguments(tmp_path: Path, argv: list[str], message: str,
                              capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "drive.mcap"
    write_drive(src, seconds=0.2, sensors=("velodyne_left",), extra_topics=False)
    port = free_port()
    assert main(["replay", str(src), "--quiet", "--listen", f"tcp/127.0.0.1:{port}", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err


def test_record_and_localize_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["record", str(tmp_path / "missing" / "out.mcap")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["record", str(tmp_path / "out.txt")]) == 2
    assert "must end in .mcap" in capsys.readouterr().err
    assert main(["record", str(tmp_path / "out.mcap"), "--zstd-level", "30"]) == 2
    assert "--zstd-level 30: must be within -7..22" in capsys.readouterr().err
    assert main(["record", str(tmp_path / "out.mcap"), "--zstd-level", "5", "--compression", "lz4"]) == 2
    assert "--zstd-level 5 is for --compression zstd, not lz4" in capsys.readouterr().err
    assert main(["record", str(tmp_path / "out.mcap"), "--duration", "-1"]) == 2
    assert "--duration -1.0: must be > 0 seconds" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
    assert main(["localize", "--model", str(tmp_path / "none.pt")]) == 2
    assert "none.pt: no such checkpoint" in capsys.readouterr().err
    # Sensor names are the model's (its rig's): checked against the checkpoint, before any session.
    tiny = tiny_checkpoint(tmp_path / "tiny.pt")
    assert main(["localize", "--model", str(tiny), "--sensors", "L1,Z3"]) == 2
    assert "unknown sensor 'Z3'" in capsys.readouterr().err
    (tmp_path / "m.pt").write_bytes(b"x")
    assert main(["localize", "--model", str(tmp_path / "m.pt"), "--name", "a/b"]) == 2
    assert "one key chunk" in capsys.readouterr().err
    assert main(["localize", "--model", str(tmp_path / "m.pt"), "--sensors", "L1", "--pace", "R"]) == 2
    assert "--pace R: not among --sensors L1" in capsys.readouterr().err
    assert main(["localize", "--model", str(tmp_path / "m.pt")]) == 2
    assert "m.pt: not a readable torch checkpoint" in capsys.readouterr().err
    assert main(["localize", "--model", str(tmp_path / "m.pt"), "--device", "cuda:99"]) == 2
    assert "--device cuda:99: " in capsys.readouterr().err


def test_preload_refuses_what_would_not_fit_in_memory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from unloc_stream.live import replay as replay_mod
    src = tmp_path / "drive.mcap"
    counts = write_drive(src, seconds=1.0)
    with McapReader(src) as reader:
        topics = sorted(reader.topics())
        held, nbytes = replay_mod.preload_messages(reader, src, topics)
        assert len(held) == sum(counts.values()) and nbytes == sum(len(m.data) for m in held)
        assert [type(m.data) for m in held] == [bytes] * len(held)
        # The machine's memory cannot be made small for a test: the reading of /proc/meminfo is.
        monkeypatch.setattr(replay_mod, "available_memory_bytes", lambda: 200_000)
        with pytest.raises(UnlocError, match=rf"^{src}: --preload: the chosen channels need more than 0 MB"):
            replay_mod.preload_messages(reader, src, topics)


def test_the_idle_writer_hands_over_in_order_when_it_falls_behind(tmp_path: Path, monkeypatch) -> None:
    """With yield_cpu (--idle-priority) an idle-priority thread writes; once the backlog passes
    TAKEOVER_BACKLOG the recorder's own thread takes over for good (here forced mid-drive), and the file
    still holds every message, in order, bytes and times unchanged."""
    import threading

    from unloc_stream.live import recorder as recorder_mod
    src = tmp_path / "drive.mcap"
    write_drive(src, seconds=2.0, sensors=("velodyne_left",), extra_topics=False)
    source = _messages(src)
    expected = sum(len(v) for v in source.values())
    port = free_port()
    out = tmp_path / "rec.mcap"
    stop = threading.Event()
    with session(port, listen=True) as sess, processes(tmp_path) as procs:
        rec = recorder_mod.Recorder(sess, PREFIX, out, progress=False, yield_cpu=True)
        thread = threading.Thread(target=rec.run, args=(stop,), daemon=True)
        thread.start()
        try:
            procs.start("replay", unloc("replay", str(src), "--quiet", "--prefix", PREFIX, "--connect",
                                        f"tcp/127.0.0.1:{port}"))
            wait_for(lambda: rec.stats.messages >= 10, 20.0, "the idle writer's first messages")
            assert rec.stats.writer == "idle priority"
            monkeypatch.setattr(recorder_mod, "TAKEOVER_BACKLOG", -1)  # "behind" from now on
            wait_for(lambda: rec.stats.messages >= expected, 20.0, "the recorder to write every message")
        finally:
            stop.set()
            thread.join(timeout=30)
    assert not thread.is_alive()
    assert rec.stats.writer.startswith("idle priority, then normal after ")
    handed_at = int(rec.stats.writer.split("after ")[1].split()[0])
    assert 10 <= handed_at < expected
    assert _messages(out) == source


def test_the_recorder_says_how_many_messages_wait_to_be_written(tmp_path: Path, monkeypatch) -> None:
    """The progress line shows the backlog once WAITING_SHOWN messages wait, and the summary its peak; the
    messages are written as they came (the recorder's own queue and writer, no session needed)."""
    import io

    from unloc_stream.live import recorder as recorder_mod
    from unloc_stream.live.recorder import WAITING_SHOWN, Recorder, _Incoming
    from unloc_stream.live.wire import WireTimes, local_schema
    from unloc_stream.mcap.writer import McapWriter
    from unloc_stream.progress import Progress
    from unloc_stream.topics import topic_to_key

    out = tmp_path / "rec.mcap"
    rec = Recorder(None, PREFIX, out, progress=False, order_hold_s=0.0)  # each written as it is taken
    rec._schemas["/unloc/estimate/w"] = local_schema("/unloc/estimate/w", "unloc.PoseEstimate")
    n = WAITING_SHOWN + 10
    for i in range(n):
        times = WireTimes(T0 + i, T0 + i, i, "/unloc/estimate/w").pack()
        rec._queue.put(_Incoming(topic_to_key("/unloc/estimate/w", PREFIX), b"\x80", times))
    log = io.StringIO()
    bar = Progress("record rec.mcap", unit="msgs", stream=log, interval_s=0.0)
    with McapWriter(out) as writer:
        rec._drain(writer, bar, block_s=0.0)
    lines = log.getvalue().splitlines()
    assert len(lines) == n
    assert lines[0].endswith(f" | {n - 1} waiting")  # the first written, the rest still queued
    assert lines[n - 1 - WAITING_SHOWN].endswith(f" | {WAITING_SHOWN} waiting")
    assert not any("waiting" in line for line in lines[n - WAITING_SHOWN:])
    assert rec.stats.as_dict()["max_waiting"] == n - 1 and rec.stats.messages == n
    assert [m[0] for m in _messages(out)["/unloc/estimate/w"]] == [T0 + i for i in range(n)]
    # Far behind (here WAITING_WARNED at 25): one warning line, the first time only, also with --quiet.
    monkeypatch.setattr(recorder_mod, "WAITING_WARNED", 25)
    rec = Recorder(None, PREFIX, tmp_path / "far.mcap", progress=False, order_hold_s=0.0)
    rec._schemas["/unloc/estimate/w"] = local_schema("/unloc/estimate/w", "unloc.PoseEstimate")
    for i in range(n):
        times = WireTimes(T0 + i, T0 + i, i, "/unloc/estimate/w").pack()
        rec._queue.put(_Incoming(topic_to_key("/unloc/estimate/w", PREFIX), b"\x80", times))
    quiet = io.StringIO()
    with McapWriter(tmp_path / "far.mcap") as writer:
        rec._drain(writer, Progress("record far.mcap", stream=quiet, enabled=False), block_s=0.0)
    assert quiet.getvalue().splitlines() == [
        "record: 29 messages wait to be written: the host's CPU is short for this recorder (`--compression "
        "none` writes with the least); none is dropped, but they take memory until written"]


def test_a_recorder_whose_disk_fills_keeps_what_it_had_flushed(tmp_path: Path) -> None:
    """A write failure (the file-size limit standing in for a full disk) ends the recorder with one line
    naming the error and the partial file, which stays readable up to its last flush: a live drive
    cannot be recorded again (the writer removed it before)."""
    import shlex

    src = tmp_path / "drive.mcap"
    write_drive(src, seconds=2.0)  # about 0.4 MB: at half speed 0.2 MB/s, a flush every second
    out = tmp_path / "rec.mcap"
    port = free_port()
    net = ["--prefix", PREFIX]
    record = shlex.join(unloc("record", str(out), "--quiet", "--compression", "none", *net,
                              "--listen", f"tcp/127.0.0.1:{port}"))
    with processes(tmp_path) as procs:
        rec = procs.start("record", ["bash", "-c", f"ulimit -f 250 && exec {record}"])  # 250 KiB at most
        _token_up(port, recorder_token_key(PREFIX, "recorder"))
        procs.start("replay", unloc("replay", str(src), "--rate", "0.5", "--quiet", *net,
                                    "--connect", f"tcp/127.0.0.1:{port}"))
        assert rec.wait(timeout=30) == 2
        err = procs.stderr("record").strip().splitlines()
    partial = tmp_path / "rec.mcap.partial"
    assert err[-1] == (f"unloc record: error: {partial}: write failed: File too large; what was recorded up "
                       f"to its last flush is kept in {partial} (`unloc info` and `unloc replay` read it)")
    assert not out.exists() and 0 < partial.stat().st_size <= 250 * 1024
    kept = _messages(partial, tolerate=True)["/velodyne_left"]
    source = _messages(src)["/velodyne_left"]
    assert 3 <= len(kept) < len(source) and kept == source[:len(kept)]
