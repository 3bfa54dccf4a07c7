"""Benchmark of `unloc score A.mcap B.mcap ...`: the time of N files in one run against N times one file.

Writes N synthetic drives of the same length (tools/fixtures/sample_mcap.py, another seed each) and a
randomly initialised checkpoint, then times, in this process after one warm-up run (imports, first
allocations), scoring through the library (`evaluate` and `score_many` with ScoreSettings, what `unloc
score` runs): the first file alone, all N files in one run, and the first alone again (the two single
runs bracket the long one, so a machine that slows down meanwhile shows as their spread). Prints one
JSON object with the ratio t(N files) / (N × t(one file)) (goal: 1 ± 0.05); a fresh process adds its start
(torch's import, a few seconds) once per run, not once per file.

    .venv/bin/python tools/bench/score_many.py --files 4 --samples 24
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _timed(files: list[Path], report: Path, common: dict[str, object]) -> float:
    """Wall seconds of scoring `files` in this process through the library (evaluate for one file,
    score_many for several; what `unloc score` runs), its output kept off the screen."""
    import contextlib
    import io

    from unloc_stream.batch.evaluation import ScoreSettings, evaluate
    from unloc_stream.batch.score_many import score_many

    settings = ScoreSettings(files=tuple(files), report=report, **common)  # type: ignore[arg-type]
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        if len(files) > 1:
            score_many(settings)
        else:
            evaluate(settings)
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> dict[str, float]:
    """Run the benchmark; returns (and prints) its figures."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--files", type=int, default=4, help="sequences scored together (default 4)")
    parser.add_argument("--samples", type=int, default=24, help="samples per sequence (default 24)")
    parser.add_argument("--workers", type=int, default=1, help="decoder processes per run (default 1)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--tiny", action="store_true", help="the tests' tiny network instead of small")
    args = parser.parse_args(argv)
    if args.files < 2 or args.samples < 2:
        parser.error("--files and --samples must be >= 2")

    import torch

    from tools.fixtures.sample_mcap import TINY_CONFIG, trajectory, write_drive
    from unloc_core.checkpoint import save_checkpoint
    from unloc_core.config import preset
    from unloc_core.model import UnLoc
    from unloc_core.normalize import PoseNormalizer
    from unloc_stream.rig import default_sensors

    sensors = ("velodyne_left", "mono_left", "radar")
    with tempfile.TemporaryDirectory(prefix="unloc-bench-many-") as tmp:
        d = Path(tmp)
        files = [write_drive(d / f"seq{i}.mcap", n_samples=args.samples, sensors=sensors, seed=11 + i)
                 for i in range(args.files)]
        torch.manual_seed(0)
        _, pos, _ = trajectory(args.samples, 0, 1)
        cfg = preset("small", **TINY_CONFIG) if args.tiny else preset("small")
        chosen = default_sensors().subset(sensors)
        save_checkpoint(d / "model.pt", UnLoc(cfg, chosen), PoseNormalizer.fit(pos), chosen)
        common = {"model": d / "model.pt", "workers": args.workers, "threads": args.threads, "quiet": True,
                  "no_plots": True}
        _timed([files[1]], d / "r0", common)
        one_a = _timed([files[0]], d / "r1", common)
        many = _timed(files, d / "rn", common)
        one_b = _timed([files[0]], d / "r1", common)
    one = (one_a + one_b) / 2
    result = {"files": args.files, "samples_per_file": args.samples, "one_file_s": round(one, 3),
              "one_file_spread_s": round(abs(one_a - one_b), 3), "n_files_s": round(many, 3),
              "ratio_to_n_times_one": round(many / (args.files * one), 3)}
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
