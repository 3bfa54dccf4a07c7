"""`unloc model`: stage shapes and parameter counts of a preset, as a table and as JSON."""

from __future__ import annotations

import json

import pytest

from unloc_core.config import preset
from unloc_core.model import UnLoc, count_parameters
from unloc_stream.cli import main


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
    assert info["params"]["total"] == count_parameters(UnLoc(preset("small")))
    assert info["params"]["total"] == sum(v for k, v in info["params"].items() if k != "total")


def test_unloc_model_table_and_bad_points(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["model", "--preset", "small", "--points", "300"]) == 0
    out = capsys.readouterr().out
    assert "CBD4" in out and "slot_attention" in out and "total" in out
    assert main(["model", "--points", "0"]) == 2
    assert "--points must be positive" in capsys.readouterr().err
