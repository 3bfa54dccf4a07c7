"""`unloc score`: an estimate per sample and combination, repeatable, Table II, recorded mode, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from tools.fixtures.sample_mcap import TINY_CONFIG, trajectory, write_drive
from unloc_core.checkpoint import save_checkpoint
from unloc_core.config import preset
from unloc_core.model import UnLoc
from unloc_core.normalize import PoseNormalizer
from unloc_stream.batch.report import read_tum
from unloc_stream.cli.main import main
from unloc_stream.mcap import foxglove_msgs as fm
from unloc_stream.mcap.reader import McapReader, decode
from unloc_stream.mcap.writer import McapWriter
from unloc_stream.rig import default_sensors

N = 10
SENSORS = ("velodyne_left", "mono_left", "radar")


def _checkpoint(path: Path, sensors: tuple[str, ...], seed: int = 0) -> Path:
    torch.manual_seed(seed)
    _, pos, _ = trajectory(N, 0, 1)
    chosen = default_sensors().subset(sensors)
    save_checkpoint(path, UnLoc(preset("small", **TINY_CONFIG), chosen), PoseNormalizer.fit(pos), chosen)
    return path


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("score")
    return {
        "dir": d,
        "drive": write_drive(d / "drive.mcap", n_samples=N, sensors=SENSORS),
        "model": _checkpoint(d / "model.pt", SENSORS),
    }


def _estimates(path: Path) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    with McapReader(path) as r:
        for msg in r.messages():
            d = decode(msg)
            if msg.topic.startswith("/unloc/estimate/"):
                assert msg.log_time_ns == d["timestamp_ns"]
                out.setdefault(msg.topic, []).append(d)
            elif msg.topic.startswith("/unloc/pose/"):
                out.setdefault(msg.topic, []).append(
                    {"timestamp_ns": d.timestamp_ns, "position": d.position.tolist()}
                )
            else:
                out.setdefault(msg.topic, []).append({"log_time_ns": msg.log_time_ns})
    return out


def _score(setup: dict[str, Path], *extra: str) -> int:
    return main(
        ["score", str(setup["drive"]), "--model", str(setup["model"]), "--threads", "1", "-q", *extra]
    )


def test_scored_file_report_and_repeatability(setup, capsys) -> None:
    d = setup["dir"]
    assert _score(setup, "-o", str(d / "a.mcap"), "--report", str(d / "rep"), "--workers", "1") == 0
    assert _score(setup, "-o", str(d / "b.mcap"), "--workers", "0", "--batch-size", "8") == 0
    printed = capsys.readouterr().out.splitlines()
    fusion = [line for line in printed if line.startswith("fusion: ")]
    assert len(fusion) == 2 and all(f.startswith("fusion: mean (equal weights)") for f in fusion), printed
    a, b = _estimates(d / "a.mcap"), _estimates(d / "b.mcap")
    sample_times = [m["log_time_ns"] for m in a["/unloc/samples"]]
    assert len(sample_times) == N and len(a["/ground_truth/sample"]) == N
    for combo in ("fused", "L1", "C1", "R"):
        est = a[f"/unloc/estimate/{combo}"]
        assert [e["sample_index"] for e in est] == list(range(N))
        assert [e["timestamp_ns"] for e in est] == sample_times
        assert [p["timestamp_ns"] for p in a[f"/unloc/pose/{combo}"]] == sample_times
        assert [e["pose"] for e in est] == [e["pose"] for e in b[f"/unloc/estimate/{combo}"]]
    fused = a["/unloc/estimate/fused"][0]
    assert [s["sensor"] for s in fused["sensors"]] == list(SENSORS)
    singles = [a[f"/unloc/estimate/{c}"][0]["pose"]["position"]["x"] for c in ("L1", "C1", "R")]
    assert fused["pose"]["position"]["x"] == pytest.approx(np.mean(singles))

    rep = json.loads((d / "rep" / "report.json").read_text())
    assert list(rep["combinations"]) == ["fused", "L1", "C1", "R"]
    assert all(c["count"] == N for c in rep["combinations"].values())
    stamps, pos, _ = read_tum(d / "rep" / "estimate_L1.tum")
    assert stamps.tolist() == sample_times
    expect = [[e["pose"]["position"][k] for k in "xyz"] for e in a["/unloc/estimate/L1"]]
    assert np.array_equal(pos, np.array(expect))
    _, truth_p, _ = read_tum(d / "rep" / "truth.tum")
    err = np.linalg.norm(pos - truth_p, axis=1)
    assert rep["combinations"]["L1"]["translation_m"]["mean"] == pytest.approx(err.mean())
    assert rep["combinations"]["L1"]["translation_m"]["rmse"] == pytest.approx(np.sqrt((err**2).mean()))

    # Without a model: the recorded estimates scored against the truth give the same figures.
    assert main(["score", str(d / "a.mcap"), "--report", str(d / "rep2"), "--no-plots"]) == 0
    rep2 = json.loads((d / "rep2" / "report.json").read_text())
    for combo, stats in rep["combinations"].items():
        assert rep2["combinations"][combo]["translation_m"] == pytest.approx(stats["translation_m"])
        assert rep2["combinations"][combo]["rotation_deg"] == pytest.approx(stats["rotation_deg"], abs=1e-6)
    assert (
        main(
            [
                "score",
                str(d / "a.mcap"),
                "--truth",
                str(setup["drive"]),
                "--report",
                str(d / "rep3"),
                "--no-plots",
            ]
        )
        == 0
    )
    rep3 = json.loads((d / "rep3" / "report.json").read_text())
    assert rep3["combinations"]["fused"]["translation_m"] == pytest.approx(
        rep["combinations"]["fused"]["translation_m"]
    )


def test_ablation_scores_table_ii_combinations(setup, capsys) -> None:
    d = setup["dir"]
    assert _score(setup, "-o", str(d / "abl.mcap"), "--ablation", "--workers", "0", "--batch-size", "4") == 0
    out = capsys.readouterr().out
    assert "L2+C2+R" in out and "not scored" in out
    est = _estimates(d / "abl.mcap")
    names = sorted(t.removeprefix("/unloc/estimate/") for t in est if t.startswith("/unloc/estimate/"))
    assert names == sorted(["L1", "C1", "R", "L1+C1+R", "all"])
    assert all(len(est[f"/unloc/estimate/{n}"]) == N for n in names)
    # L1+C1+R is every sensor here: the same poses as `all`.
    assert [e["pose"] for e in est["/unloc/estimate/L1+C1+R"]] == [
        e["pose"] for e in est["/unloc/estimate/all"]
    ]
    assert _score(setup, "-o", str(d / "sel.mcap"), "--sensors", "L1,R", "--workers", "0") == 0
    sel = _estimates(d / "sel.mcap")
    assert sorted(t for t in sel if t.startswith("/unloc/estimate/")) == [
        "/unloc/estimate/L1",
        "/unloc/estimate/R",
        "/unloc/estimate/fused",
    ]


def test_bad_input_one_line_no_partial_output(setup, tmp_path: Path, capsys) -> None:
    other = _checkpoint(tmp_path / "other.pt", ("velodyne_right",))
    out = tmp_path / "s.mcap"
    rc = main(
        ["score", str(setup["drive"]), "--model", str(other), "-o", str(out), "--report", str(tmp_path / "r")]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "velodyne_right" in err and "drive.mcap" in err
    rc = _score(setup, "-o", str(out), "--sensors", "L2")
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "lacks sensor(s) velodyne_right" in err
    rc = _score(setup, "-o", str(tmp_path / "missing" / "s.mcap"))  # before any work, with worker processes
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.endswith(f"cannot write: directory {tmp_path / 'missing'} does not exist")
    rc = main(["score", str(setup["model"]), "--model", str(setup["model"]), "-o", str(out)])
    assert rc == 2 and "model.pt" in capsys.readouterr().err
    rc = main(["score", str(setup["drive"]), "--report", str(tmp_path / "r")])
    assert rc == 2 and "/unloc/estimate/" in capsys.readouterr().err
    r_time = _estimates(setup["drive"])["/radar"][3]["log_time_ns"]
    # samples whose sensor topics are not in the file (a scored file has the groups but no frames)
    scored = tmp_path / "scored.mcap"
    assert _score(setup, "-o", str(scored), "--workers", "0", "--sensors", "L1") == 0
    rc = main(["score", str(scored), "--model", str(setup["model"]), "-o", str(out), "--workers", "0"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "/velodyne_left but the file has no such topic" in err and "scored.mcap" in err
    # recorded estimates without any ground truth
    lonely = tmp_path / "lonely.mcap"
    with McapWriter(lonely) as w:
        w.write(
            "/unloc/estimate/w1",
            "unloc.PoseEstimate",
            {
                "timestamp_ns": 5,
                "frame_id": "world",
                "combination": "w1",
                "sensors": [],
                "model_id": "m",
                "latency_ms": 1.0,
                "pose": {
                    "position": {"x": 0, "y": 0, "z": 0},
                    "orientation": {"x": 0, "y": 0, "z": 0, "w": 1},
                },
            },
            5,
        )
    rc = main(["score", str(lonely), "--report", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "no ground truth" in err and "/ground_truth/<sensor>" in err
    # a damaged radar scan: the decoder worker's error comes back as one line, the output is removed
    broken = tmp_path / "broken.mcap"
    with McapReader(setup["drive"]) as r, McapWriter(broken) as w:
        for msg in r.messages():
            data = msg.data
            if msg.topic == "/radar" and msg.log_time_ns == r_time:
                data = fm.compressed_image(b"\x89PNG\r\n\x1a\n" + b"x" * 64, "png", r_time, "radar")
                data = data.SerializeToString()
            w.write_raw(
                msg.topic,
                msg.schema_name,
                msg.message_encoding,
                msg.schema_encoding,
                msg.schema_data,
                data,
                msg.log_time_ns,
            )
    rc = main(["score", str(broken), "--model", str(setup["model"]), "-o", str(out), "--workers", "1", "-q"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert f"broken.mcap: /radar message at log time {r_time}" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "broken.mcap",
        "lonely.mcap",
        "other.pt",
        "scored.mcap",
    ]


def test_an_interrupted_report_leaves_no_scored_file(setup, tmp_path: Path, monkeypatch, capsys) -> None:
    """Ctrl-C while the report is written (after scoring): neither the report nor SCORED.mcap is left."""
    from unloc_stream.batch import report
    def interrupted(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(report, "write_report", interrupted)
    out = tmp_path / "s.mcap"
    assert _score(setup, "-o", str(out), "--report", str(tmp_path / "r")) == 130
    assert not out.exists() and not (tmp_path / "r").exists()
    assert "interrupted" in capsys.readouterr().err


def test_report_takes_the_world_frame_from_the_file(setup, tmp_path) -> None:
    """A converted file's metadata `dataset.world_frame` reaches the report (its meta, and the plots'
    orientation: Oxford's x northing goes up); recorded estimates take it from the --truth file."""
    from unloc_stream.batch.scoring import map_origin_of, world_frame_of
    from unloc_stream.errors import FormatError

    world = "UTM: x northing, y easting, z down"
    drive = write_drive(tmp_path / "oxford.mcap", n_samples=N, sensors=SENSORS,
                        metadata={"dataset": {"name": "oxford", "world_frame": world}})
    assert world_frame_of(drive) == world and world_frame_of(setup["drive"]) == ""
    framed = write_drive(tmp_path / "map.mcap", n_samples=2, sensors=SENSORS, metadata={
        "frames": {"map_origin_x": "600000.0", "map_origin_y": "5700000.0"}})
    assert map_origin_of(framed) == (600_000.0, 5_700_000.0) and map_origin_of(drive) == (0.0, 0.0)
    bad = write_drive(tmp_path / "bad.mcap", n_samples=2, sensors=SENSORS,
                      metadata={"frames": {"map_origin_x": "east"}})
    with pytest.raises(FormatError, match=r"bad\.mcap: metadata frames: map_origin_x/_y is not a number"):
        map_origin_of(bad)
    assert main(["score", str(drive), "--model", str(setup["model"]), "--threads", "1", "-q", "--workers",
                 "0", "-o", str(tmp_path / "s.mcap"), "--report", str(tmp_path / "rep"), "--no-plots"]) == 0
    assert json.loads((tmp_path / "rep" / "report.json").read_text())["meta"]["world frame"] == world
    assert main(["score", str(tmp_path / "s.mcap"), "--truth", str(drive), "--report", str(tmp_path / "rec"),
                 "--no-plots"]) == 0
    assert json.loads((tmp_path / "rec" / "report.json").read_text())["meta"]["world frame"] == world
    assert main(["score", str(tmp_path / "s.mcap"), "--report", str(tmp_path / "bare"), "--no-plots"]) == 0
    assert "world frame" not in json.loads((tmp_path / "bare" / "report.json").read_text())["meta"]
