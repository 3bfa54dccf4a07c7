"""`unloc score A.mcap B.mcap ...`: a row per sequence and one for all, equal to scoring each file alone;
the same report from two torchrun processes; nothing left behind when one sequence fails."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from torchrun_helpers import run_torchrun

from tools.fixtures.sample_mcap import TINY_CONFIG, trajectory, write_drive
from unloc_core.checkpoint import save_checkpoint
from unloc_core.config import preset
from unloc_core.model import UnLoc
from unloc_core.normalize import PoseNormalizer
from unloc_stream.batch.evaluation import ScoreSettings
from unloc_stream.batch.score_many import score_many
from unloc_stream.cli.main import main
from unloc_stream.rig import default_sensors

SENSORS = ("velodyne_left", "mono_left")


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("many")
    torch.manual_seed(0)
    _, pos, _ = trajectory(8, 0, 1)
    chosen = default_sensors().subset(SENSORS)
    save_checkpoint(d / "model.pt", UnLoc(preset("small", **TINY_CONFIG), chosen), PoseNormalizer.fit(pos),
                    chosen)
    return {
        "dir": d,
        "model": d / "model.pt",
        "a": write_drive(d / "seq_a.mcap", n_samples=6, sensors=SENSORS, seed=3),
        "b": write_drive(d / "seq_b.mcap", n_samples=9, sensors=SENSORS, seed=5),
    }


def _score(setup: dict[str, Path], *args: str) -> int:
    return main(["score", *args, "--model", str(setup["model"]), "--threads", "1", "--workers", "0", "-q",
                 "--no-plots"])


def test_rows_per_sequence_equal_single_files_and_all_pools_them(setup, tmp_path: Path, capsys) -> None:
    d = setup["dir"]
    assert _score(setup, str(setup["a"]), "--report", str(tmp_path / "one_a")) == 0
    assert _score(setup, str(setup["a"]), str(setup["b"]), "-o", str(tmp_path / "scored"),
                  "--report", str(tmp_path / "both")) == 0
    out = capsys.readouterr().out
    assert "| seq_a |" in out and "| seq_b |" in out and "| all |" in out
    doc = json.loads((tmp_path / "both" / "report.json").read_text())
    alone = json.loads((tmp_path / "one_a" / "report.json").read_text())["combinations"]
    assert list(doc["sequences"]) == ["seq_a", "seq_b"]
    assert doc["sequences"]["seq_a"] == alone  # the same figures as scoring the file alone
    for name, whole in doc["combinations"].items():
        parts = [doc["sequences"][s][name] for s in ("seq_a", "seq_b")]
        assert whole["count"] == sum(p["count"] for p in parts) == 15
        mean = sum(p["count"] * p["translation_m"]["mean"] for p in parts) / whole["count"]
        assert whole["translation_m"]["mean"] == pytest.approx(mean, rel=1e-12)
        assert whole["translation_m"]["max"] == max(p["translation_m"]["max"] for p in parts)
    text = (tmp_path / "both" / "report.md").read_text()
    assert "| Seq | fused | L1 | C1 |" in text and text.count("| seq_") == 2
    assert (tmp_path / "both" / "seq_b" / "report.md").is_file()
    assert sorted(p.name for p in (tmp_path / "scored").iterdir()) == ["seq_a.mcap", "seq_b.mcap"]
    assert not list(d.glob(".*sequences"))
    # The library call the command makes, with its settings: the same report, and the tracks by sequence.
    lib = score_many(ScoreSettings(files=(setup["a"], setup["b"]), model=setup["model"],
                                   report=tmp_path / "lib", threads=1, workers=0, quiet=True, no_plots=True))
    assert sorted(lib) == ["seq_a", "seq_b"] and len(lib["seq_b"]["fused"].timestamps_ns) == 9
    assert json.loads((tmp_path / "lib" / "report.json").read_text())["combinations"] == doc["combinations"]


def test_a_failing_sequence_leaves_no_report_and_no_scored_file(setup, tmp_path: Path, capsys) -> None:
    bad = tmp_path / "seq_c.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 64)
    code = main(["score", str(setup["a"]), str(bad), "--model", str(setup["model"]), "--threads", "1",
                 "--workers", "0", "-q", "--no-plots", "-o", str(tmp_path / "scored"),
                 "--report", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code != 0 and len(err) == 1 and "seq_c.mcap" in err[0]
    assert not (tmp_path / "r").exists() and list((tmp_path / "scored").iterdir()) == []
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    same = tmp_path / "other" / "seq_a.mcap"
    same.parent.mkdir()
    same.write_bytes(setup["a"].read_bytes())
    assert main(["score", str(setup["a"]), str(same), "--model", str(setup["model"]), "--report",
                 str(tmp_path / "r")]) != 0
    assert "another input has the name 'seq_a'" in capsys.readouterr().err


def test_two_torchrun_processes_give_the_single_process_report(setup, tmp_path: Path) -> None:
    files = [str(setup["a"]), str(setup["b"])]
    assert _score(setup, *files, "--report", str(tmp_path / "single")) == 0
    run = run_torchrun(2, ["score", *files, "--model", str(setup["model"]), "--threads", "1",
                           "--workers", "0", "-q", "--no-plots", "--report", str(tmp_path / "sharded")])
    assert run.returncode == 0, run.stderr[-2000:]
    assert "rank 0/2: seq_a.mcap" in run.stdout and "rank 1/2: seq_b.mcap" in run.stdout
    single = json.loads((tmp_path / "single" / "report.json").read_text())
    sharded = json.loads((tmp_path / "sharded" / "report.json").read_text())
    assert sharded["sequences"] == single["sequences"]
    assert sharded["combinations"] == single["combinations"]
