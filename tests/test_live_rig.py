"""The live worker and the recorder run on the drive's own rig: its sensors, topics and nominal rates."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from live_helpers import unloc

from tools.fixtures.sample_mcap import TINY_CONFIG, write_drive
from unloc_core.checkpoint import save_checkpoint
from unloc_core.config import preset
from unloc_core.model import UnLoc
from unloc_core.normalize import PoseNormalizer
from unloc_core.sensors import SensorSet
from unloc_stream.live.worker import MAX_AGE_CAP_S, Predictor, Worker, WorkerOptions
from unloc_stream.mcap.reader import McapReader, decode
from unloc_stream.rig import Rig, SensorSpec, rig_of_file

RIG = {"lidar_top": "lidar", "cam_front": "camera", "cam_back": "camera"}


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("liverig")
    path = write_drive(d / "drive.mcap", n_samples=12, rig=RIG)  # 4 Hz, 3 s
    sensors = SensorSet.of(RIG)
    torch.manual_seed(0)
    model = d / "model.pt"
    save_checkpoint(model, UnLoc(preset("small", **TINY_CONFIG), sensors),
                    PoseNormalizer((0.0, 0.0, 0.0), 10.0), sensors)
    return {"dir": d, "drive": path, "model": model}


def test_the_worker_takes_sensors_topics_and_rates_from_the_rig(drive: dict[str, Path]) -> None:
    rig = rig_of_file(drive["drive"])
    assert rig.rates() == dict.fromkeys(RIG, 4.0)
    predictor = SimpleNamespace(sensors=tuple(RIG), sensor_set=SensorSet.of(RIG), rig=None)
    worker = Worker(None, predictor, WorkerOptions("unloc/x", rig=rig))
    assert worker.model_sensors == tuple(RIG) and worker.selected == tuple(RIG)
    assert {s: st.nominal_hz for s, st in worker.states.items()} == dict.fromkeys(RIG, 4.0)
    assert worker.states["cam_back"].max_age_s(None) == 0.8  # 5 periods of 0.25 s, capped
    # A drive whose rig gives other topics: the worker subscribes and follows tokens on those.
    moved = Rig(tuple(SensorSpec(s.name, s.modality, f"/car{s.topic}", s.rate_hz, s.frame_id)
                      for s in rig.sensors))
    worker = Worker(None, predictor, WorkerOptions("unloc/x", rig=moved))
    assert worker.topics["lidar_top"] == "/car/lidar_top"
    assert worker.topic_sensor["/car/cam_back"] == "cam_back"
    # Without a rig: the default one; a sensor of the model that it lacks has no nominal rate.
    worker = Worker(None, SimpleNamespace(sensors=("velodyne_left", "sonar")), WorkerOptions("unloc/x"))
    assert worker.states["velodyne_left"].nominal_hz == 20.0 and worker.states["radar"].nominal_hz == 4.0
    sonar = worker.states["sonar"]
    assert sonar.nominal_hz == 0.0 and sonar.max_age_s(None) == MAX_AGE_CAP_S
    # The rig a checkpoint records (its training files') serves when no drive is given.
    trained = Predictor.from_checkpoint(drive["model"])
    assert trained.sensor_set == SensorSet.of(RIG) and trained.rig is None


def test_the_pipeline_localizes_and_records_a_drive_of_other_sensor_names(drive: dict[str, Path]) -> None:
    out = drive["dir"] / "poses.mcap"
    summary_path = drive["dir"] / "summary.json"
    argv = ["pipeline", str(drive["drive"]), "--model", str(drive["model"]), "-o", str(out), "--drain", "1",
            "--prefix", "unloc/rig", "--summary-json", str(summary_path), "--preload", "-q"]
    res = subprocess.run(unloc(*argv), capture_output=True, text=True, timeout=150)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads(summary_path.read_text())
    assert summary["poses"] > 0
    assert {s: v["sent"] for s, v in summary["sensors"].items()} == dict.fromkeys(RIG, 12)
    with McapReader(out) as reader:
        ests = [decode(m) for m in reader.messages(["/unloc/estimate/worker"])]
    assert len(ests) == summary["poses"]
    assert {s["sensor"] for e in ests for s in e["sensors"]} <= set(RIG)
    assert any(e["combination"] == "lidar_top+cam_front+cam_back" for e in ests)
    assert rig_of_file(out) == rig_of_file(drive["drive"])  # the recording carries the drive's rig
