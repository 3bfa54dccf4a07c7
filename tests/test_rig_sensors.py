"""A rig is data: a drive with other sensor names trains, scores and localizes; old checkpoints still load."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from tools.fixtures.sample_mcap import TINY_CONFIG, write_drive
from unloc_core.checkpoint import load_checkpoint as load_core
from unloc_core.config import preset
from unloc_core.frames import ImageFrame, LidarFrame, RadarFrame
from unloc_core.localizer import Localizer
from unloc_core.model import UnLoc
from unloc_core.normalize import PoseNormalizer
from unloc_core.sensors import Modality, SensorSet
from unloc_stream import ScoreSettings, TrainSettings, evaluate, train
from unloc_stream.cli.main import main
from unloc_stream.errors import FormatError
from unloc_stream.mcap.reader import McapReader
from unloc_stream.rig import Rig, default_rig, default_sensors, load_checkpoint, rig_of_file

RIG = {"lidar_top": "lidar", "cam_front": "camera", "cam_back": "camera"}


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("rig")
    drive = write_drive(d / "drive.mcap", n_samples=12, rig=RIG)
    (d / "tiny.json").write_text(json.dumps(TINY_CONFIG))
    train(TrainSettings(files=(drive,), output=d / "model.pt", config=d / "tiny.json", epochs=1, batch_size=4,
                        threads=1, workers=0, no_cache=True, holdout_every=4, frames="samples", quiet=True))
    return {"dir": d, "drive": drive, "model": d / "model.pt"}


def test_a_drive_of_other_sensor_names_trains_and_scores(trained: dict[str, Path]) -> None:
    rig = rig_of_file(trained["drive"])
    assert rig.names() == tuple(RIG) and rig.topics()["cam_back"] == "/cam_back"
    ck = load_checkpoint(trained["model"])
    assert ck.version == 3 and ck.sensors == ("lidar_top", "cam_front", "cam_back")
    assert ck.sensor_set.modality_of("cam_back") is Modality.CAMERA and ck.sensor_set.aliases == ()
    assert sorted(ck.build_model().cameras) == ["cam_back", "cam_front"]  # small: each camera its own stream
    assert Rig.from_dict(ck.meta["rig"]).names() == tuple(RIG)  # the training rig, for the live worker
    result = evaluate(ScoreSettings(files=(trained["drive"],), model=trained["model"],
                                    output=trained["dir"] / "scored.mcap", workers=0, threads=1, quiet=True))
    stats = result.stats
    assert {"fused", "lidar_top", "cam_front", "cam_back"} <= set(stats)
    assert all(np.isfinite(stats[c].translation_m.mean) and stats[c].count == 12 for c in stats)
    with McapReader(trained["dir"] / "scored.mcap") as reader:
        topics = set(reader.topics())
    assert {"/unloc/estimate/fused", "/unloc/estimate/cam_front", "/unloc/pose/lidar_top"} <= topics


def test_a_localizer_of_other_sensor_names_checks_frames_by_the_rig(trained: dict[str, Path]) -> None:
    loc = Localizer.from_checkpoint(trained["model"], device="cpu")
    rng = np.random.default_rng(0)
    frames = {"cam_front": ImageFrame(rng.integers(0, 256, (40, 40), dtype=np.uint8), 5, "bayer_rggb8"),
              "lidar_top": LidarFrame(rng.normal(0, 10, (300, 4)).astype(np.float32), 7)}
    pred = loc.predict(frames, pace="lidar_top")
    assert pred.combination == "cam_front+lidar_top" and pred.fused.timestamp_ns == 7
    assert np.isfinite(pred.fused.position).all()
    with pytest.raises(ValueError, match="cam_back: expected a ImageFrame, got LidarFrame"):
        loc.predict({"cam_back": frames["lidar_top"]})
    with pytest.raises(ValueError, match=r"unknown sensor 'L1' \(known: lidar_top, cam_front, cam_back\)"):
        loc.predict(frames, sensors=["L1"])


def test_a_checkpoint_of_format_2_loads_with_the_default_rig(tmp_path: Path) -> None:
    cfg = preset("small", **TINY_CONFIG)
    sensors = default_sensors().subset("L1,C1,R")
    torch.manual_seed(0)
    model = UnLoc(cfg.with_(camera_streams=("mono_left", "mono_right", "mono_rear")))
    path = tmp_path / "v2.pt"
    # The format this unloc wrote before sensor sets: sensor names only, camera streams in the config.
    normalizer = PoseNormalizer((1.0, 2.0, 0.0), 5.0).to_dict()
    torch.save({"format": "unloc-checkpoint", "version": 2, "config": model.cfg.to_dict(),
                "state_dict": model.state_dict(), "normalizer": normalizer,
                "sensors": list(sensors.names), "meta": {"epochs": 3}}, path)
    with pytest.raises(ValueError, match=r"v2\.pt: checkpoint format version 2 names its sensors without "
                                         "their modality"):
        load_core(path)
    ck = load_checkpoint(path)
    assert ck.sensors == ("velodyne_left", "mono_left", "radar")
    assert ck.sensor_set.short_name("radar") == "R" and ck.sensor_set.modality_of("C1") is Modality.CAMERA
    assert sorted(ck.build_model().cameras) == ["mono_left", "mono_rear", "mono_right"]
    assert ck.model_id == load_checkpoint(path).model_id
    loc = Localizer.from_checkpoint(path, device="cpu", legacy=default_sensors())
    scan = RadarFrame(np.random.default_rng(0).uniform(0, 1, (60, 200)).astype(np.float32),
                      np.linspace(0, 2 * np.pi, 60, endpoint=False), 9, 0.3)
    assert loc.predict({"R": scan}).combination == "R"
    assert main(["model", "--checkpoint", str(path), "--points", "200", "--json"]) == 0


def test_sensor_sets_and_rigs_refuse_what_they_cannot_mean(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="sensor 'sonar': unknown modality 'sound'"):
        SensorSet.of({"sonar": "sound"})
    with pytest.raises(ValueError, match="is not a sensor name"):
        SensorSet.of({"a+b": "lidar"})
    with pytest.raises(ValueError, match="alias X names 'b', not a sensor of the set"):
        SensorSet.of({"a": "lidar"}, {"X": "b"})
    with pytest.raises(ValueError, match="lidar in one and camera in another"):
        SensorSet.of({"a": "lidar"}).merged(SensorSet.of({"a": "camera"}))
    with pytest.raises(FormatError, match=r"f\.mcap: rig sensor 0 \(a\): modality 'sonar'"):
        Rig.from_dict({"sensors": [{"name": "a", "modality": "sonar", "topic": "/a", "rate_hz": 1.0,
                                    "frame_id": "a"}]}, "f.mcap")
    with pytest.raises(FormatError, match="rate_hz -1 is not a rate"):
        Rig.from_dict({"sensors": [{"name": "a", "modality": "lidar", "topic": "/a", "rate_hz": -1,
                                    "frame_id": "a"}]}, "f.mcap")
    # A file without a recorded rig has the default one.
    plain = write_drive(tmp_path / "plain.mcap", n_samples=2, sensors=("velodyne_left",))
    assert rig_of_file(plain) == default_rig()


def test_the_model_core_names_no_dataset_sensor() -> None:
    core = Path(__file__).resolve().parents[1] / "unloc_core"
    modalities = {str(m) for m in Modality}
    names = [n for n in default_sensors() if n not in modalities]
    for path in core.glob("*.py"):
        text = path.read_text()
        assert not [n for n in names if n in text], path
