"""Benchmark of data-parallel training on the CPU: one process with one torch thread and with N threads
against `torchrun --nproc-per-node N` (gloo) with one thread each, the same drive, global batch and
epochs. The speed-up is against the faster single process (on a loaded machine N threads of one
process can be much slower than one).

The prepared-input cache is filled first, so both runs time training only; the figure is the samples/s
of each run's last epoch (the first includes process and allocator warm-up) and their ratio.

    .venv/bin/python tools/bench/train_ddp.py --procs 2 --samples 48 --epochs 3
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _last_epoch_rate(stdout: str) -> float:
    rates = re.findall(r"^epoch \d+/\d+ loss \S+ ([0-9.]+) samples/s", stdout, flags=re.M)
    if not rates:
        raise SystemExit(f"no epoch line in the output:\n{stdout[-1000:]}")
    return float(rates[-1])


def _run(cmd: list[str], env: dict[str, str]) -> str:
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=3600)
    if run.returncode != 0:
        raise SystemExit(f"{' '.join(cmd[:6])}... failed: {run.stderr.strip()[-800:]}")
    return run.stdout


def main(argv: list[str] | None = None) -> dict[str, float]:
    """Run both trainings; print and return the figures."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--procs", type=int, default=2, help="processes (and threads of the single run)")
    parser.add_argument("--samples", type=int, default=48, help="samples of the drive (default 48)")
    parser.add_argument("--epochs", type=int, default=3, help="epochs of each run (default 3)")
    parser.add_argument("--batch-size", type=int, default=6, help="global batch (default 6)")
    parser.add_argument("--preset", choices=("tiny", "small"), default="tiny", help="network size")
    args = parser.parse_args(argv)

    from tools.fixtures.sample_mcap import TINY_CONFIG, write_drive

    with tempfile.TemporaryDirectory(prefix="unloc-bench-ddp-") as tmp:
        d = Path(tmp)
        drive = write_drive(d / "drive.mcap", n_samples=args.samples, sensors=("velodyne_left", "mono_left"))
        size = ["--preset", "small"]
        if args.preset == "tiny":
            (d / "tiny.json").write_text(json.dumps(TINY_CONFIG))
            size = ["--config", str(d / "tiny.json")]
        common = [str(drive), *size, "--batch-size", str(args.batch_size), "--epochs", str(args.epochs),
                  "--holdout-every", "0", "--frames", "samples", "--no-map", "--cache-dir", str(d / "cache"),
                  "--workers", "1", "-q", "--force"]
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        unloc = [sys.executable, "-m", "unloc_stream", "train"]
        _run([*unloc, *common, "-o", str(d / "warm.pt"), "--epochs", "1"], env)  # fills the cache
        single = {t: _last_epoch_rate(_run([*unloc, *common, "-o", str(d / "one.pt"), "--threads", str(t)],
                                           {**env, "OMP_NUM_THREADS": str(t)})) for t in (1, args.procs)}
        many = _last_epoch_rate(_run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                                      "--nproc-per-node", str(args.procs), "-m", "unloc_stream", "train",
                                      *common, "-o", str(d / "many.pt"), "--threads", "1"],
                                     {**env, "OMP_NUM_THREADS": "1"}))
    result = {"procs": args.procs, "preset": args.preset, "batch_size": args.batch_size,
              "one_process_1_thread_samples_per_s": single[1],
              f"one_process_{args.procs}_threads_samples_per_s": single[args.procs],
              "ddp_samples_per_s": many, "speed_up": round(many / max(single.values()), 3)}
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
