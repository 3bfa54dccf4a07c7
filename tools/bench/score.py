"""Benchmark of `unloc score`: scoring throughput against the model's own forward throughput, and peak RSS.

Writes a synthetic drive (tools/fixtures/sample_mcap.py) once as it is and once four times as long, and
a randomly initialised checkpoint of the chosen preset (or takes --model). Then, each in a fresh process:

1. score the 1x file (decoding in worker processes, batches through the network, estimates to MCAP),
   note the peak RSS, then run only the network (Localizer.predict_prepared, same batch size) over the
   same samples' prepared inputs: the ratio scoring/forward samples per second is the overlap figure
   (goal >= 0.9);
2. score the 4x file and note its peak RSS (goal: the same as the 1x file, since scoring streams).

Prints one JSON object and a short table.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _peak_rss_mb() -> tuple[float, float]:
    """Peak resident set of this process and of its finished children (decoder workers), MB."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return own / 1024.0, kids / 1024.0


def child(args: argparse.Namespace) -> None:
    """One measurement in this process; prints a JSON line."""
    import torch

    from unloc_core.localizer import Localizer
    from unloc_stream.batch.samples import PrepareFactory, load_prepared
    from unloc_stream.batch.scoring import score_with_model

    out = Path(args.out)
    res = score_with_model(
        Path(args.file),
        Path(args.model),
        out,
        batch_size=args.batch_size,
        workers=args.workers,
        progress=False,
        threads=args.threads,
    )
    own, kids = _peak_rss_mb()
    report = {
        "file": args.file,
        "samples": res.samples,
        "score_s": res.seconds,
        "score_samples_per_s": res.samples_per_s,
        "steady_samples_per_s": res.steady_samples_per_s,
        "inference_s": res.inference_seconds,
        "torch_threads": torch.get_num_threads(),
        "peak_rss_mb": own,
        "workers_peak_rss_mb": kids,
        "file_mb": Path(args.file).stat().st_size / 1e6,
    }
    if args.forward:
        loc = Localizer.from_checkpoint(args.model, device="auto")
        sensors = list(loc.sensors)
        _, inputs, _ = load_prepared(
            Path(args.file), sensors, PrepareFactory(loc.cfg.to_dict()), "bench", None, workers=0
        )
        inputs = [x for x in inputs if x]
        bs = args.batch_size
        loc.predict_prepared(inputs[:bs])  # warm-up
        if loc.device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for b0 in range(0, len(inputs), bs):
            loc.predict_prepared(inputs[b0 : b0 + bs])
        if loc.device.type == "cuda":
            torch.cuda.synchronize()
        dt = time.perf_counter() - t0
        report["forward_samples_per_s"] = len(inputs) / dt
        report["ratio"] = report["score_samples_per_s"] / report["forward_samples_per_s"]
        report["steady_ratio"] = report["steady_samples_per_s"] / report["forward_samples_per_s"]
    print(json.dumps(report))


def _run_child(file: Path, model: Path, out: Path, args: argparse.Namespace, forward: bool) -> dict:
    cmd = [
        sys.executable,
        __file__,
        "--child",
        "--file",
        str(file),
        "--model",
        str(model),
        "--out",
        str(out),
        "--batch-size",
        str(args.batch_size),
        "--workers",
        str(args.workers),
    ]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    if forward:
        cmd.append("--forward")
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"benchmark child failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> int:
    """Parse options, prepare the files, run the two measurements, print the figures."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--samples", type=int, default=320, help="samples of the 1x file (80 s at 4 Hz)")
    parser.add_argument("--sensors", default="velodyne_left,mono_left,radar", help="sensors of the drive")
    parser.add_argument("--preset", default="small", help="model preset of the random checkpoint")
    parser.add_argument("--model", help="use this checkpoint instead of a random one")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2) - 1))
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: scorer's choice)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--forward", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--file", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args)
        return 0

    import numpy as np
    import torch

    from tools.fixtures.sample_mcap import trajectory, write_drive
    from unloc_core.checkpoint import save_checkpoint
    from unloc_core.config import preset
    from unloc_core.model import UnLoc
    from unloc_core.normalize import PoseNormalizer
    from unloc_stream.rig import default_sensors

    sensors = tuple(s.strip() for s in args.sensors.split(",") if s.strip())
    with tempfile.TemporaryDirectory(prefix="unloc-bench-score-") as tmp:
        d = Path(tmp)
        one = write_drive(d / "drive_1x.mcap", n_samples=args.samples, sensors=sensors)
        four = write_drive(d / "drive_4x.mcap", n_samples=args.samples, sensors=sensors, repeat=4)
        if args.model:
            model = Path(args.model)
        else:
            torch.manual_seed(0)
            _, pos, _ = trajectory(args.samples, 0, 1)
            model = d / "model.pt"
            chosen = default_sensors().subset(sensors)
            save_checkpoint(model, UnLoc(preset(args.preset), chosen), PoseNormalizer.fit(np.asarray(pos)),
                            chosen)
        r1 = _run_child(one, model, d / "scored_1x.mcap", args, forward=True)
        r4 = _run_child(four, model, d / "scored_4x.mcap", args, forward=False)
    result = {
        "preset": args.preset if not args.model else str(args.model),
        "sensors": list(sensors),
        "batch_size": args.batch_size,
        "workers": args.workers,
        "cpu_count": os.cpu_count(),
        "cuda": torch.cuda.is_available(),
        "1x": r1,
        "4x": r4,
        "rss_ratio_4x_over_1x": r4["peak_rss_mb"] / r1["peak_rss_mb"],
    }
    print(json.dumps(result, indent=2))
    print(
        f"\nscoring {r1['score_samples_per_s']:.2f} samples/s, forward only "
        f"{r1['forward_samples_per_s']:.2f} samples/s ({r1['torch_threads']} torch threads both), "
        f"ratio {r1['ratio']:.2f} (goal >= 0.9); after the first batch "
        f"{r1['steady_samples_per_s']:.2f} samples/s, ratio {r1['steady_ratio']:.2f}"
    )
    print(
        f"peak RSS 1x ({r1['samples']} samples, {r1['file_mb']:.1f} MB): {r1['peak_rss_mb']:.0f} MB; "
        f"4x ({r4['samples']} samples, {r4['file_mb']:.1f} MB): {r4['peak_rss_mb']:.0f} MB "
        f"(ratio {result['rss_ratio_4x_over_1x']:.2f}, goal 1.0)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
