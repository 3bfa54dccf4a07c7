"""Training metrics beside the checkpoint: TensorBoard events (read back with tensorboard's own reader)
and a CSV, both equal to the run's history, continued without repeats by --resume."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.compat.proto.event_pb2 import Event
from tensorboard.compat.proto.summary_pb2 import Summary
from tensorboard.summary.writer.event_file_writer import EventFileWriter

from tools.fixtures.sample_mcap import TINY_CONFIG, write_drive
from unloc_core.checkpoint import load_checkpoint
from unloc_stream.batch.train_metrics import metrics_paths
from unloc_stream.cli.main import main


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("metrics")
    cfg = d / "tiny.json"
    cfg.write_text(json.dumps(TINY_CONFIG))
    return write_drive(d / "drive.mcap", n_samples=12, sensors=("velodyne_left", "mono_left")), cfg


def _train(drive: tuple[Path, Path], out: Path, epochs: int, *extra: str) -> None:
    path, cfg = drive
    size = [] if "--resume" in extra else ["--config", str(cfg)]
    assert main(["train", str(path), "-o", str(out), *size, "--epochs", str(epochs), "--batch-size", "4",
                 "--lr", "1e-3", "--threads", "1", "--workers", "0", "--no-cache", "--holdout-every", "3",
                 "--frames", "samples", "--no-map", "-q", *extra]) == 0


def _scalars(events: Path) -> dict[str, list[tuple[int, float]]]:
    acc = EventAccumulator(str(events))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_events_and_csv_hold_every_epoch_and_resume_continues_them(drive, tmp_path: Path, capsys) -> None:
    ckpt = tmp_path / "m.pt"
    _train(drive, ckpt, 2)
    csv_path, events = metrics_paths(ckpt)
    history = load_checkpoint(ckpt).meta["history"]
    tags = _scalars(events)
    assert {"train/loss", "val/loss", "train/lr", "val/L1/t_mean_m", "val/C1/r_median_deg"} <= set(tags)
    assert [s for s, _ in tags["train/loss"]] == [1, 2]
    for (step, value), h in zip(tags["train/loss"], history, strict=True):
        assert step == h["epoch"] and value == pytest.approx(h["loss"], rel=1e-6)
    for (_, value), h in zip(tags["val/L1/t_mean_m"], history, strict=True):
        assert value == pytest.approx(h["validation"]["velodyne_left"]["t_mean_m"], rel=1e-6)
    assert all(v > 0 for _, v in tags["val/loss"])
    assert [v for _, v in tags["train/lr"]] == pytest.approx([1e-3, 1e-3])

    rows = list(csv.DictReader(csv_path.open()))
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    assert [float(r["train/loss"]) for r in rows] == pytest.approx([h["loss"] for h in history], rel=1e-12)
    assert float(rows[1]["val/C1/t_median_m"]) == pytest.approx(
        history[1]["validation"]["mono_left"]["t_median_m"], rel=1e-12)
    assert int(rows[1]["step"]) == 2 * int(rows[0]["step"]) > 0

    # A row and a point of an epoch the checkpoint never reached (a run cut short between the two
    # writes) are dropped on resume.
    with csv_path.open("a") as f:
        f.write("3," + ",".join("9" for key in rows[0] if key != "epoch") + "\n")
    stray = EventFileWriter(str(events), filename_suffix=".stray")
    stray.add_event(Event(wall_time=1.0, step=3, summary=Summary(value=[Summary.Value(
        tag="train/loss", simple_value=99.0)])))
    stray.close()
    _train(drive, ckpt, 3, "--resume")
    capsys.readouterr()
    history = load_checkpoint(ckpt).meta["history"]
    rows = list(csv.DictReader(csv_path.open()))
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3]
    assert float(rows[2]["train/loss"]) == pytest.approx(history[2]["loss"], rel=1e-12)
    points = _scalars(events)["train/loss"]
    assert [s for s, _ in points] == [1, 2, 3]
    assert points[2][1] == pytest.approx(history[2]["loss"], rel=1e-6)

    # A new run (--force) starts its metrics anew.
    _train(drive, ckpt, 1, "--force")
    assert [int(r["epoch"]) for r in csv.DictReader(csv_path.open())] == [1]
    assert [s for s, _ in _scalars(events)["train/loss"]] == [1]
