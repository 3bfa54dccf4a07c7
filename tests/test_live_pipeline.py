"""`unloc pipeline` end to end, and replay -> router -> worker -> recorder across four processes."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import pytest
from live_helpers import (
    GT_TOPIC,
    processes,
    query,
    session,
    tiny_checkpoint,
    unloc,
    wait_for,
    write_drive,
    write_no_sensor_file,
)
from mcap_chunks import chunk_offsets, chunks

from unloc_stream.live.config import free_port
from unloc_stream.live.recorder import recorder_token_key
from unloc_stream.live.worker import status_key, worker_token_key
from unloc_stream.mcap import schemas
from unloc_stream.mcap.reader import McapReader, decode
from unloc_stream.utm import utm_to_wgs84


def _read(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with McapReader(path) as r:
        for m in r.messages():
            out.setdefault(m.topic, []).append(m)
    return out


def test_pipeline_replays_localizes_records_and_sums_up(tmp_path: Path) -> None:
    # Trained (as its meta says) on a map with a UTM origin: the worker also gives LocationFix.
    frame = {"frame_id": "map", "map_origin": [600000.0, 5700000.0, 0.0], "utm_zone": "30U"}
    ckpt = tiny_checkpoint(tmp_path / "tiny.pt", meta={"frame": frame})
    drive = tmp_path / "drive.mcap"
    counts = write_drive(drive, seconds=1.5)
    out = tmp_path / "poses.mcap"
    summary_path = tmp_path / "summary.json"
    # The replay publishes from memory here (the demo's end-to-end test streams it from the file).
    argv = ["pipeline", str(drive), "--model", str(ckpt), "-o", str(out), "--sensors", "L1,C1", "--preload",
            "--drain", "1.5", "--prefix", "unloc/pipe", "--summary-json", str(summary_path),
            "--compression", "none"]
    res = subprocess.run(unloc(*argv), capture_output=True, text=True, timeout=150)
    assert res.returncode == 0, res.stderr[-3000:]
    assert {c.compression for c in chunks(out)} == {""}  # the recorder got the pipeline's --compression
    summary = json.loads(summary_path.read_text())
    assert summary["exit_codes"] == {"replay": 0, "worker": 0, "recorder": 0}
    # What the replay itself reports holding: every message of the drive.
    assert summary["preloaded_bytes"] == sum(len(m.data) for msgs in _read(drive).values() for m in msgs)
    assert summary["frames_replayed"] == sum(counts.values())
    assert summary["sensors"]["velodyne_left"]["sent"] == counts["/velodyne_left"]
    assert summary["sensors"]["velodyne_left"]["lost"] == 0
    assert summary["poses"] > 0 and summary["recorded_estimates"] == summary["poses"]
    assert "latency p50" in res.stdout and "velodyne_left" in res.stdout
    msgs = _read(out)
    # The replayed channels come back unchanged.
    with McapReader(drive) as r:
        for topic in counts:
            src = [(m.log_time_ns, m.data) for m in r.messages([topic])]
            assert sorted((m.log_time_ns, m.data) for m in msgs[topic]) == sorted(src), topic
    ests = [decode(m) for m in msgs["/unloc/estimate/worker"]]
    assert len(ests) == summary["poses"] == len(msgs["/unloc/pose/worker"])
    lidar_times = {m.log_time_ns for m in msgs["/velodyne_left"]}
    for m, est in zip(msgs["/unloc/estimate/worker"], ests, strict=True):
        schemas.validate("unloc.PoseEstimate", est)
        assert m.log_time_ns == est["timestamp_ns"] in {s["timestamp_ns"] for s in est["sensors"]}
        assert {s["sensor"] for s in est["sensors"]} <= {"velodyne_left", "mono_left"}
    # The LiDAR (20 Hz) paces; the camera takes over only while the LiDAR looks stalled (a loaded machine).
    assert sum(e["timestamp_ns"] in lidar_times for e in ests) >= 0.8 * len(ests)
    assert "/unloc/worker/worker/status" in msgs and GT_TOPIC in msgs
    # Each estimate also hangs the estimated vehicle in the tree: /tf map -> base_link/worker.
    tfs = [decode(m) for m in msgs["/tf"]]
    assert len(tfs) == len(ests) and {(t.parent_frame_id, t.child_frame_id) for t in tfs} == {
        ("map", "base_link/worker")}
    assert [float(t.translation[0]) for t in tfs] == [e["pose"]["position"]["x"] for e in ests]
    fixes = [decode(m) for m in msgs["/unloc/fix/worker"]]
    p = ests[0]["pose"]["position"]
    lat, lon = utm_to_wgs84(600000.0 + p["x"], 5700000.0 + p["y"], "30U")
    assert len(fixes) == len(ests) and (fixes[0].latitude, fixes[0].longitude) == pytest.approx((lat, lon))
    assert fixes[0].frame_id == "base_link/worker"
    # The worker's status is on the drive's clock, so the recording keeps the drive's timeline.
    drive_times = [m.log_time_ns for topic in counts for m in msgs[topic]]
    status_times = [m.log_time_ns for m in msgs["/unloc/worker/worker/status"]]
    assert min(drive_times) <= min(status_times) and max(status_times) <= max(drive_times) + 30 * 10**9
    # `unloc score` compares the recorded estimates with the recorded ground truth.
    argv = ["score", str(out), "--report", str(tmp_path / "report"), "--no-plots", "-q"]
    scored = subprocess.run(unloc(*argv), capture_output=True, text=True, timeout=120)
    assert scored.returncode == 0, scored.stderr[-2000:]
    report = json.loads((tmp_path / "report" / "report.json").read_text())
    assert report["combinations"]["worker"]["count"] == summary["poses"]
    # The truth is x = 100 + 5 m/s * t; a random-weight model lands near its normaliser offset (100, 200, 0).
    assert 0 < report["combinations"]["worker"]["translation_m"]["mean"] < 50


def test_pipeline_quiet_with_a_topic_list(tmp_path: Path) -> None:
    """-q: no status, progress or ready line, no summary on stdout (the JSON file has it); --topics as one
    comma list reaches the replay, which sends those channels only."""
    ckpt = tiny_checkpoint(tmp_path / "tiny.pt")
    drive = tmp_path / "drive.mcap"
    counts = write_drive(drive, seconds=1.0)
    summary_path = tmp_path / "summary.json"
    argv = ["pipeline", "--topics", "/velodyne_left,/velodyne_right", str(drive), "--model", str(ckpt),
            "-o", str(tmp_path / "poses.mcap"), "--sensors", "L1", "--drain", "1", "--prefix", "unloc/pq",
            "--summary-json", str(summary_path), "-q"]
    res = subprocess.run(unloc(*argv), capture_output=True, text=True, timeout=150)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout == ""
    for chatter in ("pipeline:", "ready under", "msg/s", "ETA"):
        assert chatter not in res.stderr, res.stderr
    summary = json.loads(summary_path.read_text())
    assert summary["frames_replayed"] == counts["/velodyne_left"] + counts["/velodyne_right"]
    assert summary["poses"] > 0


def test_router_mode_replay_router_worker_recorder(tmp_path: Path) -> None:
    ckpt = tiny_checkpoint(tmp_path / "tiny.pt", sensors=("velodyne_left",))
    drive = tmp_path / "drive.mcap"
    write_drive(drive, seconds=1.0, sensors=("velodyne_left",), extra_topics=False)
    out = tmp_path / "rec.mcap"
    port = free_port()
    router_cfg = tmp_path / "router.json5"
    router_cfg.write_text(json.dumps({"mode": "router", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}))
    client = ["--prefix", "unloc/rt", "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}"]
    with processes(tmp_path) as procs:
        # The router: a Python session in router mode (the view, which needs no model), from a config file.
        procs.start("router", unloc("view", "--port", "0", "--prefix", "unloc/rt", "--zenoh-config",
                                    str(router_cfg)))
        wait_for(lambda: "serving on" in procs.stdout("router"), 20.0, "the router")
        procs.start("record", unloc("record", str(out), "--quiet", *client))
        procs.start("worker", unloc("localize", "--model", str(ckpt), *client))
        with session(port, mode="client") as s:
            for key in (recorder_token_key("unloc/rt", "recorder"), worker_token_key("unloc/rt", "worker")):
                wait_for(lambda k=key: any(r.ok is not None for r in s.liveliness().get(k, timeout=0.3)),
                         60.0, key)
            info = s.info
            assert info.routers_zid() and not info.peers_zid()
        tokens = [recorder_token_key("unloc/rt", "recorder"), worker_token_key("unloc/rt", "worker")]
        rep = procs.start("replay", unloc("replay", str(drive), "--quiet", "--wait-for", ",".join(tokens),
                                          "--wait-subscribers", "20", *client))
        assert rep.wait(timeout=40) == 0, procs.stderr("replay")
        # Stop once the worker has every frame (the router sends the recorder's copy in the same step).
        with session(port, mode="client") as s:
            def frames_in() -> int:
                status = query(s, status_key("unloc/rt", "worker"), {"op": "status"})
                return int(status["sensors"].get("velodyne_left", {}).get("frames_in", 0))
            seen: list[int] = []
            deadline = time.monotonic() + 15.0
            while time.monotonic() < deadline and not (seen and seen[-1] >= 20):
                seen.append(frames_in())
                time.sleep(0.2)
        time.sleep(1.0)
        assert procs.stop("worker") == 0, procs.stderr("worker")
        assert procs.stop("record") == 0, procs.stderr("record")
        assert procs.stop("router") == 0, procs.stderr("router")
    msgs = _read(out)
    sent = [m.log_time_ns for m in _read(drive)["/velodyne_left"]]
    got = sorted(m.log_time_ns for m in msgs["/velodyne_left"])
    assert got == sent, ({t: len(v) for t, v in msgs.items()}, seen[-3:])
    ests = [decode(m) for m in msgs.get("/unloc/estimate/worker", [])]
    assert ests and all(e["combination"] == "L1" for e in ests), {t: len(v) for t, v in msgs.items()}


def test_pipeline_fails_clearly_when_a_child_fails(tmp_path: Path) -> None:
    """A replay that fails after the processes started (a chunk damaged in a file whose end is intact,
    which only reading it finds): exit 2, the child's error and one line of the pipeline's, no output."""
    drive = tmp_path / "drive.mcap"
    write_drive(drive, seconds=1.0, sensors=("velodyne_left",), extra_topics=False)
    at, length = chunk_offsets(drive)[0]
    data = bytearray(drive.read_bytes())
    data[at + length // 2] ^= 0xFF
    drive.write_bytes(bytes(data))
    ckpt = tiny_checkpoint(tmp_path / "tiny.pt")
    out = tmp_path / "poses.mcap"
    argv = ["pipeline", str(drive), "--model", str(ckpt), "-o", str(out), "--prefix", "unloc/pf"]
    res = subprocess.run(unloc(*argv), capture_output=True, text=True, timeout=120)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert any("unloc replay: error:" in ln and "drive.mcap" in ln for ln in lines), res.stderr
    assert lines[-1].startswith("unloc pipeline: error: pipeline: replay failed (exit codes: replay 2, ")
    assert lines[-1].endswith("no output written")
    assert res.stdout == ""  # no summary of a run that failed
    assert not out.exists() and not (tmp_path / "poses.mcap.partial").exists()


def test_pipeline_checks_its_input_before_starting_anything(tmp_path: Path, capsys) -> None:
    from unloc_stream.cli.main import main

    drive = tmp_path / "drive.mcap"
    write_drive(drive, seconds=0.3, sensors=("velodyne_left",), extra_topics=False)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    no_sensors = tmp_path / "gt.mcap"
    write_no_sensor_file(no_sensors)
    ckpt = tiny_checkpoint(tmp_path / "tiny.pt")
    out = tmp_path / "poses.mcap"
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(drive.read_bytes()[:-100])
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    taken = tmp_path / "taken.mcap"
    taken.write_bytes(b"a user's file")
    model = ["--model", str(ckpt)]
    lidar_only = tmp_path / "lidar.mcap"
    write_drive(lidar_only, seconds=0.3, sensors=("lidar",), extra_topics=False)
    cam_model = tiny_checkpoint(tmp_path / "camera.pt", sensors=("mono_left",))
    for args, message in (([str(junk), *model], "junk.mcap: not an MCAP file: bad magic at byte 0"),
                          ([str(no_sensors), *model], "gt.mcap: no sensor topics among"),
                          ([str(drive), "--rate", "0", *model], "--rate 0.0: must be > 0"),
                          ([str(drive), "--topics", "/radar", *model], "drive.mcap: no channel '/radar'"),
                          ([str(cut), *model], "cut.mcap: no closing magic: the file was not finished"),
                          ([str(drive), "--model", str(bad)], "bad.pt: not a readable torch checkpoint"),
                          ([str(drive), *model, "--sensors", "L1,XX"], "--sensors/--pace: "),
                          ([str(drive), *model, "--sensors", "R"], "tiny.pt was not trained for radar"),
                          ([str(drive), *model, "--max-age", "-1"], "--max-age -1.0: must be > 0"),
                          ([str(drive), *model, "--sensors", "L2"],
                           "drive.mcap: none of the sensors it sends (velodyne_left) is one the worker uses "
                           "(velodyne_right: chosen by --sensors), so no pose could be published"),
                          ([str(lidar_only), "--model", str(cam_model)],
                           "lidar.mcap: none of the sensors it sends (lidar) is one the worker uses "
                           "(mono_left: those the model was trained for), so no pose could be published"),
                          ([str(drive), *model, "--name", "a/b"], "--name 'a/b': must be one key chunk")):
        started = time.monotonic()
        assert main(["pipeline", *args, "-o", str(out)]) == 2
        err = capsys.readouterr().err
        assert len(err.splitlines()) == 1 and message in err, err
        assert time.monotonic() - started < 5.0  # refused before any process (model loading) started
        assert not out.exists() and not (tmp_path / "poses.mcap.partial").exists()
    assert main(["pipeline", str(drive), "--model", str(ckpt), "-o", str(taken)]) == 2
    assert "taken.mcap: exists (use --force to replace it)" in capsys.readouterr().err
    assert taken.read_bytes() == b"a user's file"
    # --no-shm is the pipeline's; an abbreviation never stands for another option (--mode is not --model).
    assert main(["pipeline", str(junk), "--model", str(ckpt), "-o", str(out), "--no-shm"]) == 2
    assert "junk.mcap: not an MCAP file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["pipeline", str(drive), "--mode", "client", "-o", str(out)])
    assert "the following arguments are required: --model" in capsys.readouterr().err


def test_summary_says_why_no_pose_was_published() -> None:
    from unloc_stream.live.summaries import pipeline_text

    base = {"file": "a.mcap", "output": "p.mcap", "wall_s": 1.0, "frames_replayed": 40, "recorded": 40,
            "poses": 0, "recorded_estimates": 0, "predictions_skipped": 0, "latency_ms": None,
            "sensors": {}, "exit_codes": {"replay": 0, "worker": 0, "recorder": 0}}
    fast = pipeline_text({**base, "fast": True}).splitlines()
    assert fast[-1] == ("  no pose was published: with --fast the replay can end before the worker's "
                        "first prediction; replay at --rate 1")
    paced = pipeline_text({**base, "fast": False}).splitlines()
    assert paced[-1].startswith("  no pose was published: no pacing-sensor frame arrived fresh")
    assert "no pose" not in pipeline_text({**base, "poses": 3, "recorded_estimates": 3})
