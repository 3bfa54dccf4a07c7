"""`make demo` scaled down: every step of tools/demo.py with tiny drives, a tiny model and one epoch."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_tiny_demo_runs_every_step_and_caches(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    cmd = [sys.executable, str(ROOT / "tools" / "demo.py"), "--out", str(out), "--tiny"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=400, cwd=ROOT)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    text = res.stdout
    for step in range(1, 12):
        assert f"[{step}/11]" in text and "done in" in text
    assert "open them in Foxglove" in text
    for name in ("train.mcap", "test.mcap", "live.mcap", "scored.mcap"):
        assert (out / name).stat().st_size > 5_000 and str(out / name) in text
    report = json.loads((out / "report" / "report.json").read_text())
    combos = report["combinations"]
    every = {"L1", "L2", "C1", "C2", "C3", "R", "L1+C1+R", "L2+C2+R", "L1+L2+R", "all"}
    assert every <= set(combos)
    samples = combos["all"]["count"]
    assert samples >= 5 and all(c["count"] == samples for c in combos.values())
    # the place-recognition baseline on the same samples, and the regression-only scores beside it
    assert report["meta"]["refine"] == "retrieval" and set(report["baseline"]) == set(combos)
    assert all(b["count"] == samples for b in report["baseline"].values())
    regression = json.loads((out / "report_regression" / "report.json").read_text())
    assert regression["meta"]["refine"] == "none" and set(regression["combinations"]) == set(combos)
    assert "| regression only | place-recognition baseline |" in text
    for c in combos.values():
        assert 0.0 <= c["translation_m"]["mean"] < 1000 and 0.0 <= c["rotation_deg"]["mean"] <= 180
    assert "| L1 |" in text and "| all |" in text
    assert f"fusion: {report['meta']['fusion']}\n" in text  # the rule the table was fused with
    plots = sorted((out / "report").glob("*.png"))
    assert plots and str(plots[0]) in text
    live = json.loads((out / "live_summary.json").read_text())
    live = live.get("pipeline", live)   # the summary's top level, or under "pipeline" in older writers
    assert live["poses"] > 0 and live["exit_codes"] == {"replay": 0, "worker": 0, "recorder": 0}
    assert "| worker |" in text
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert again.returncode == 0
    assert again.stdout.count(": cached") == 11
    # A copied work folder (times kept) is still cached: the step stamps hold no absolute paths.
    moved = tmp_path / "moved"
    shutil.copytree(out, moved)
    copied = subprocess.run([*cmd[:-2], str(moved), "--tiny"], capture_output=True, text=True, timeout=120,
                            cwd=ROOT)
    assert copied.returncode == 0 and copied.stdout.count(": cached") == 11, copied.stdout[-2000:]
    assert str(moved / "scored.mcap") in copied.stdout
