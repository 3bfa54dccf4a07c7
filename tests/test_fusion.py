"""Late fusion: the equal mean, the inverse-variance weights, the consensus that leaves out a failing
sensor, the choice from a checkpoint's held-out errors, and `--fusion` in the Localizer and `unloc score`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from tools.fixtures.sample_mcap import TINY_CONFIG, trajectory, write_drive
from unloc_core.checkpoint import save_checkpoint
from unloc_core.config import preset
from unloc_core.fusion import Fusion, choose_fusion, held_out_errors
from unloc_core.geometry import euler_to_quat, quat_mean, rotation_error_deg
from unloc_core.model import UnLoc
from unloc_core.normalize import PoseNormalizer
from unloc_stream.cli.main import main
from unloc_stream.mcap.reader import McapReader, decode
from unloc_stream.rig import default_sensors

pytestmark = pytest.mark.usefixtures("one_torch_thread")

A, B, C = "velodyne_left", "mono_left", "radar"


def _yaw(deg: float) -> np.ndarray:
    return euler_to_quat(np.array([0.0, 0.0, np.radians(deg)]))


def _errors(**by_sensor: tuple[float, float]) -> dict[str, dict[str, float]]:
    return {s: {"t_mean_m": t, "r_mean_deg": r, "count": 10.0} for s, (t, r) in by_sensor.items()}


def test_mean_is_the_plain_average() -> None:
    pos = np.array([[0.0, 0, 0], [2, 0, 0], [10, 4, 0]])
    quats = np.stack([_yaw(0), _yaw(10), _yaw(20)])
    p, q = Fusion().fuse([A, B, C], pos, quats)
    np.testing.assert_allclose(p, [4.0, 4 / 3, 0.0])
    assert rotation_error_deg(q, _yaw(10)) < 1e-5
    assert Fusion().mode == "mean" and Fusion().describe() == "mean (equal weights)"


def test_weighted_is_inverse_variance_when_the_poses_agree() -> None:
    # held-out errors 1 m and 3 m: weights 1 and 1/9; the poses lie 2 m apart, within AGREE_C x 3 m,
    # so both count.
    fusion = Fusion.from_errors(_errors(**{A: (1.0, 1.0), B: (3.0, 3.0)}), "test")
    pos = np.array([[0.0, 0, 0], [2, 0, 0]])
    p, q = fusion.fuse([A, B], pos, np.stack([_yaw(0), _yaw(2)]))
    np.testing.assert_allclose(p, [2 * (1 / 9) / (1 + 1 / 9), 0, 0], atol=1e-9)
    assert rotation_error_deg(q, _yaw(0.2)) < 1e-3
    # the order of the sensors does not matter; the weights follow the names
    p2, _ = fusion.fuse([B, A], pos[::-1], np.stack([_yaw(2), _yaw(0)]))
    np.testing.assert_allclose(p2, p, atol=1e-12)
    labels = default_sensors().labels()
    assert fusion.describe([A, B], labels) == ("weighted by held-out error (test): translation L1 0.900, "
                                               "C1 0.100; rotation L1 0.900, C1 0.100")
    assert fusion.t_error_m == {A: 1.0, B: 3.0} and fusion.mode == "weighted"


def test_weighted_leaves_out_a_sensor_that_fails_on_this_frame() -> None:
    fusion = Fusion.from_errors(_errors(**{A: (1.0, 1.0), B: (1.0, 1.0), C: (1.0, 1.0)}))
    pos = np.array([[0.0, 0, 0], [0.5, 0, 0], [100, 0, 0]])
    quats = np.stack([_yaw(0), _yaw(1), _yaw(90)])
    p, q = fusion.fuse([A, B, C], pos, quats)
    mean_p, mean_q = Fusion().fuse([A, B, C], pos, quats)
    assert mean_p[0] == pytest.approx(100.5 / 3)
    np.testing.assert_allclose(p, [0.25, 0, 0], atol=1e-12)  # the 100 m outlier does not count
    assert rotation_error_deg(q, _yaw(0.5)) < 1e-6 and rotation_error_deg(mean_q, _yaw(0.5)) > 3.0
    assert abs(np.linalg.norm(q) - 1) < 1e-12


def test_the_largest_agreeing_set_wins_and_precision_breaks_ties() -> None:
    # Two sensors of 1 m agree with each other; the 0.1 m one lies 10 m away: the pair wins.
    fusion = Fusion.from_errors(_errors(**{A: (0.1, 1.0), B: (1.0, 1.0), C: (1.0, 1.0)}))
    pos = np.array([[10.0, 0, 0], [0, 0, 0], [1, 0, 0]])
    p, _ = fusion.fuse([A, B, C], pos, np.stack([_yaw(0)] * 3))
    np.testing.assert_allclose(p, [0.5, 0, 0], atol=1e-12)
    # Alone against one other, the more precise sensor wins (2 m apart > AGREE_C x 0.3 m).
    fusion = Fusion.from_errors(_errors(**{A: (0.1, 1.0), B: (0.3, 1.0)}))
    p, _ = fusion.fuse([A, B], np.array([[0.0, 0, 0], [2, 0, 0]]), np.stack([_yaw(0)] * 2))
    np.testing.assert_allclose(p, [0, 0, 0], atol=1e-12)


def test_the_held_out_median_is_the_typical_error_where_there_is_one() -> None:
    # Heavy-tailed errors: a sensor that is 0.3 m off on most frames and 50 m off on a few has a mean
    # of several metres; its median says how close it lands when it lands on the right place.
    entries = {A: {"t_mean_m": 5.0, "t_median_m": 0.3, "r_mean_deg": 2.0, "r_median_deg": 0.2},
               B: {"t_mean_m": 0.4, "r_mean_deg": 0.5}}
    fusion = Fusion.from_errors(entries)
    assert fusion.t_error_m == {A: 0.3, B: 0.4} and fusion.r_error_deg == {A: 0.2, B: 0.5}


def test_a_single_sensor_is_itself_and_an_unknown_one_is_refused() -> None:
    fusion = Fusion.from_errors(_errors(**{A: (0.0, 0.0)}))  # floored: no division by zero
    p, q = fusion.fuse([A], np.array([[3.0, 4, 5]]), _yaw(30)[None])
    np.testing.assert_allclose(p, [3, 4, 5])
    assert rotation_error_deg(q, _yaw(30)) < 1e-5
    with pytest.raises(ValueError, match="no held-out error for radar"):
        fusion.fuse([A, C], np.zeros((2, 3)), np.stack([_yaw(0), _yaw(0)]))


def test_quat_mean_aligns_to_the_most_weighted_quaternion() -> None:
    q0, q1 = _yaw(0), -_yaw(4)  # the same rotations up to the sign of the second
    assert rotation_error_deg(quat_mean(np.stack([q0, q1]), np.array([0.01, 1.0])), _yaw(4)) < 0.1
    assert rotation_error_deg(quat_mean(np.stack([q0, q1])), _yaw(2)) < 1e-5


def test_choose_fusion_from_checkpoint_meta() -> None:
    meta = {"history": [{"epoch": 1, "validation": _errors(**{A: (9.0, 9.0), B: (9.0, 9.0)})},
                        {"epoch": 2, "validation": _errors(**{A: (2.0, 1.0), B: (4.0, 2.0)})},
                        {"epoch": 3}],
            "val_files": ["val.mcap"]}
    errors, source = held_out_errors(meta)
    assert errors[A]["t_mean_m"] == 2.0 and source == "validation drives, epoch 2"
    auto = choose_fusion("auto", meta, [A, B])
    assert auto.mode == "weighted" and auto.t_error_m == {A: 2.0, B: 4.0} and auto.r_error_deg[B] == 2.0
    assert choose_fusion("mean", meta, [A, B]).mode == "mean"
    assert choose_fusion("auto", {"history": []}, [A]).mode == "mean"
    assert choose_fusion("auto", meta, [A, C]).mode == "mean"  # no error for the radar
    with pytest.raises(ValueError, match=r"m\.pt: weighted fusion needs .* none for radar"):
        choose_fusion("weighted", meta, [A, C], "m.pt")
    with pytest.raises(ValueError, match="unknown fusion 'median'"):
        choose_fusion("median", meta, [A])
    assert "held-out training samples" in held_out_errors({"history": meta["history"]})[1]


N = 10
SENSORS = (A, B, C)


@pytest.fixture(scope="module")
def scored(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("fusion")
    torch.manual_seed(0)
    _, pos, _ = trajectory(N, 0, 1)
    chosen = default_sensors().subset(SENSORS)
    model = UnLoc(preset("small", **TINY_CONFIG), chosen)
    norm = PoseNormalizer.fit(pos)
    meta = {"history": [{"epoch": 1, "validation": _errors(**{A: (1.0, 1.0), B: (2.0, 2.0), C: (8.0, 4.0)})}]}
    save_checkpoint(d / "weighted.pt", model, norm, chosen, meta)
    save_checkpoint(d / "plain.pt", model, norm, chosen)
    return {"dir": d, "drive": write_drive(d / "drive.mcap", n_samples=N, sensors=SENSORS)}


def _fused_and_singles(path: Path) -> tuple[list[np.ndarray], dict[str, list[np.ndarray]]]:
    fused, singles = [], {}
    with McapReader(path) as r:
        for msg in r.messages(topics=["/unloc/estimate/fused", "/unloc/estimate/L1", "/unloc/estimate/C1",
                                      "/unloc/estimate/R"]):
            d = decode(msg)
            p = d["pose"]["position"]
            row = np.array([p["x"], p["y"], p["z"]])
            if msg.topic.endswith("/fused"):
                fused.append(row)
            else:
                singles.setdefault(msg.topic.rsplit("/", 1)[1], []).append(row)
    return fused, singles


def _score(setup: dict[str, Path], model: str, out: str, *extra: str) -> int:
    d = setup["dir"]
    return main(["score", str(setup["drive"]), "--model", str(d / model), "-o", str(d / out), "--report",
                 str(d / f"rep_{out}"), "--no-plots", "--workers", "0", "--threads", "1", "-q", *extra])


def test_score_fuses_with_the_checkpoints_held_out_errors(scored: dict[str, Path]) -> None:
    d = scored["dir"]
    assert _score(scored, "weighted.pt", "w.mcap") == 0
    assert _score(scored, "weighted.pt", "m.mcap", "--fusion", "mean") == 0
    fused_w, singles = _fused_and_singles(d / "w.mcap")
    fused_m, _ = _fused_and_singles(d / "m.mcap")
    fusion = Fusion.from_errors(_errors(**{A: (1.0, 1.0), B: (2.0, 2.0), C: (8.0, 4.0)}))
    for i in range(N):
        per = np.stack([singles["L1"][i], singles["C1"][i], singles["R"][i]])
        quats = np.tile([0.0, 0, 0, 1], (3, 1))
        want_w = fusion.fuse(list(SENSORS), per, quats)[0]  # rotation does not enter the position
        np.testing.assert_allclose(fused_w[i], want_w, atol=1e-6)
        np.testing.assert_allclose(fused_m[i], per.mean(axis=0), atol=1e-6)
    assert max(np.linalg.norm(a - b) for a, b in zip(fused_w, fused_m, strict=True)) > 1e-3
    meta_w = json.loads((d / "rep_w.mcap" / "report.json").read_text())["meta"]
    meta_m = json.loads((d / "rep_m.mcap" / "report.json").read_text())["meta"]
    assert meta_w["fusion"].startswith("weighted by held-out error (held-out training samples, epoch 1): ")
    assert meta_m["fusion"] == "mean (equal weights)"


def test_fusion_options_refused_where_they_cannot_apply(scored: dict[str, Path], capsys) -> None:
    assert _score(scored, "plain.pt", "p.mcap", "--fusion", "weighted") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "plain.pt: weighted fusion needs the held-out error" in err
    assert not (scored["dir"] / "p.mcap").exists() and not (scored["dir"] / "p.mcap.partial").exists()
    assert _score(scored, "plain.pt", "a.mcap") == 0  # auto: the equal mean
    meta = json.loads((scored["dir"] / "rep_a.mcap" / "report.json").read_text())["meta"]
    assert meta["fusion"] == "mean (equal weights)"
    assert main(["score", str(scored["dir"] / "a.mcap"), "--report", str(scored["dir"] / "r"),
                 "--fusion", "mean"]) == 2
    assert "--fusion need --model" in capsys.readouterr().err
