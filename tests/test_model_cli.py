"""`unloc model`: stage shapes and parameter counts of a preset or a checkpoint, as a table and as JSON."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tools.fixtures.sample_mcap import TINY_CONFIG
from unloc_core.checkpoint import save_checkpoint
from unloc_core.config import preset
from unloc_core.model import UnLoc, count_parameters
from unloc_core.normalize import PoseNormalizer
from unloc_stream.cli.main import main
from unloc_stream.rig import default_sensors


def test_unloc_model_json_small(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["model", "--preset", "small", "--json", "--points", "800"]) == 0
    info = json.loads(capsys.readouterr().out)
    lidar = {r["stage"]: r for r in info["streams"]["lidar"]}
    assert lidar["CBD4"]["shape"] == [64, 3, 3, 4]
    assert lidar["CB"]["shape"] == [16, 48, 36, 16]
    assert lidar["point_mlp"]["shape"] == [800, 16]
    assert lidar["feature"]["shape"] == [1, 128]
    cam = {r["stage"]: r for r in info["streams"]["camera"]}
    assert cam["resnet.layer2"]["shape"] == [1, 128, 12, 12]
    assert cam["linear (tokens)"]["shape"] == [1, 9, 128]
    assert cam["slot_attention"]["shape"] == [1, 8, 128]
    assert cam["mlp+norm (feature)"]["shape"] == [1, 128]
    radar = [r["stage"] for r in info["streams"]["radar"]]
    assert radar[0] == "conv 3x3 1->3"
    paper = default_sensors().subset("L1,L2,C1,C2,C3,R")  # the preset shown for the paper's six sensors
    assert info["params"]["total"] == count_parameters(UnLoc(preset("small"), paper)) == 3_275_606
    assert info["params"]["total"] == sum(v for k, v in info["params"].items() if k != "total")


def test_unloc_model_table_and_bad_points(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["model", "--preset", "small", "--points", "300"]) == 0
    out = capsys.readouterr().out
    assert "CBD4" in out and "slot_attention" in out and "total" in out
    assert main(["model", "--points", "0"]) == 2
    assert "--points must be positive" in capsys.readouterr().err


def test_unloc_model_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = preset("small", **TINY_CONFIG)
    errors = {"velodyne_left": {"t_mean_m": 4.0, "r_mean_deg": 2.0, "count": 9.0},
              "radar": {"t_mean_m": 12.0, "r_mean_deg": 6.0, "count": 9.0}}
    meta = {"preset": "small", "epochs": 3, "train_files": ["a.mcap"], "val_files": ["v.mcap"],
            "history": [{"epoch": 3, "validation": errors}]}
    path = tmp_path / "m.pt"
    chosen = default_sensors().subset(["velodyne_left", "radar"])
    save_checkpoint(path, UnLoc(cfg, chosen), PoseNormalizer((0.0, 0.0, 0.0), 1.0), chosen, meta)
    assert main(["model", "--checkpoint", str(path), "--points", "500"]) == 0
    out = capsys.readouterr().out
    assert "3 epochs" in out and "trained on a.mcap; validated on v.mcap" in out
    assert "L1  velodyne_left        4.000 m    2.000 deg (9 samples)" in out
    # weights 1/16 and 1/144: shares 0.9 and 0.1
    # (4 m, 2 deg) and (12 m, 6 deg): translation and rotation both 1/16 against 1/144
    assert ("fusion: weighted by held-out error (validation drives, epoch 3): translation L1 0.900, R 0.100; "
            "rotation L1 0.900, R 0.100") in out
    assert main(["model", "--checkpoint", str(path), "--points", "500", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["checkpoint"]["held_out"]["radar"]["t_mean_m"] == 12.0
    assert info["params"]["total"] == count_parameters(UnLoc(cfg))
    assert main(["model", "--checkpoint", str(tmp_path / "missing.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "missing.pt" in err
    # Weights that do not fit the stored config are refused here as localize and score refuse them.
    import torch

    raw = torch.load(path, weights_only=True)
    key = next(iter(raw["state_dict"]))
    raw["state_dict"][key] = torch.zeros(1)
    torch.save(raw, tmp_path / "bad.pt")
    assert main(["model", "--checkpoint", str(tmp_path / "bad.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "bad.pt: weights do not match its config" in err
