"""The report directory: TUM round trip, JSON figures equal to the metrics, plots present, atomic write."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from unloc_core.metrics import error_stats, pose_errors
from unloc_stream.errors import UnlocError
from unloc_stream.report import Track, format_tum_time, parse_tum_time, read_tum, write_report, write_tum


def _track(name: str, n: int = 30, noise: float = 0.5, seed: int = 0) -> Track:
    rng = np.random.default_rng(seed)
    stamps = 1_547_131_046_353_776_123 + np.arange(n, dtype=np.int64) * 250_000_000
    t_true = np.stack([np.linspace(0, 50, n), np.sin(np.linspace(0, 3, n)) * 10, np.zeros(n)], axis=1)
    yaw = np.linspace(-3.0, 3.0, n)
    q_true = np.stack([np.zeros(n), np.zeros(n), np.sin(yaw / 2), np.cos(yaw / 2)], axis=1)
    t_est = t_true + rng.normal(0, noise, (n, 3))
    q_est = q_true + rng.normal(0, 0.01, (n, 4))
    q_est /= np.linalg.norm(q_est, axis=1, keepdims=True)
    q_est[::3] *= -1.0
    return Track(name, stamps, t_true, q_true, t_est, q_est, np.arange(n))


def test_tum_round_trip_is_exact(tmp_path: Path) -> None:
    tr = _track("fused")
    write_tum(tmp_path / "a.tum", tr.timestamps_ns, tr.t_est, tr.q_est)
    stamps, pos, quat = read_tum(tmp_path / "a.tum")
    assert stamps.tolist() == tr.timestamps_ns.tolist()
    assert np.array_equal(pos, tr.t_est) and np.array_equal(quat, tr.q_est)
    assert format_tum_time(1_547_131_046_000_000_007) == "1547131046.000000007"
    assert parse_tum_time("1547131046.5") == 1_547_131_046_500_000_000
    (tmp_path / "bad.tum").write_text("# header\n1.0 1 2 3 0 0 0 1\n2.0 1 2 3 0 0 0\n")
    with pytest.raises(UnlocError, match=r"bad\.tum:3: expected 8 values"):
        read_tum(tmp_path / "bad.tum")


def test_report_files_and_figures(tmp_path: Path) -> None:
    tracks = {"fused": _track("fused", seed=1), "L1": _track("L1", noise=1.0, seed=2)}
    out = tmp_path / "rep"
    write_report(out, tracks, sequence="drive", meta={"model": "m.pt"})
    doc = json.loads((out / "report.json").read_text())
    for name, tr in tracks.items():
        expected = error_stats(pose_errors(tr.t_true, tr.q_true, tr.t_est, tr.q_est)).to_dict()
        got = doc["combinations"][name]
        assert got["count"] == expected["count"] == 30
        for key in ("translation_m", "rotation_deg", "rmse_axis", "mae_axis"):
            assert got[key] == pytest.approx(expected[key]), key
        assert got["rmse_rotation_deg"] == pytest.approx(expected["rmse_rotation_deg"])
        assert (out / f"trajectory_{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        stamps, pos, _ = read_tum(out / f"estimate_{name}.tum")
        assert np.array_equal(pos, tr.t_est) and len(stamps) == 30
    for f in ("error_time.png", "error_cdf.png", "truth.tum", "report.md"):
        assert (out / f).stat().st_size > 100, f
    md = (out / "report.md").read_text()
    fused = doc["combinations"]["fused"]
    assert f"| drive | {fused['translation_m']['mean']:.2f}, {fused['rotation_deg']['mean']:.2f}°" in md
    assert "| Yaw | Roll | Pitch | Rot | X | Y | Z | Trans |" in md
    # a second write replaces the report; nothing else is left in the parent
    write_report(out, {"fused": tracks["fused"]}, sequence="drive")
    assert "L1" not in json.loads((out / "report.json").read_text())["combinations"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.tum", "rep"] or sorted(
        p.name for p in tmp_path.iterdir()
    ) == ["rep"]


def test_report_refuses_foreign_directory(tmp_path: Path) -> None:
    (tmp_path / "keep.txt").write_text("x")
    with pytest.raises(UnlocError, match="not an unloc report directory"):
        write_report(tmp_path, {"fused": _track("fused")}, sequence="s", plots=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt"]
