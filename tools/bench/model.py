"""Benchmark of the UnLoc network on CPU: forward time per stream at batch 1 (2 threads and 1 thread) for
each preset, the training step time, parameter counts, and the sparse-conv stack against spconv.

    .venv/bin/python tools/bench/model.py                     # both presets
    .venv/bin/python tools/bench/model.py --presets small --json out/bench-model.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from unloc_core.config import preset
from unloc_core.loss import PoseLoss
from unloc_core.model import UnLoc, count_parameters
from unloc_core.preprocess import Preprocessor
from unloc_core.sparse import spconv_available
from unloc_core.summary import dummy_frames
from unloc_stream.rig import default_sensors, paper_sensors


def _time(fn, repeat: int, warmup: int = 1) -> float:
    """Median wall time of fn() in milliseconds after `warmup` untimed calls."""
    for _ in range(warmup):
        fn()
    runs = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        runs.append((time.perf_counter() - t) * 1000.0)
    return statistics.median(runs)


def bench_forward(name: str, repeat: int, points: int) -> dict:
    """Forward time per stream, batch 1, at 2 and 1 threads."""
    cfg = preset(name)
    torch.manual_seed(0)
    model = UnLoc(cfg, default_sensors().subset(paper_sensors())).eval()
    pre = Preprocessor(cfg)
    frames = dummy_frames(cfg, points)
    out: dict = {"params": {"total": count_parameters(model), "lidar": count_parameters(model.lidar),
                            "camera": sum(count_parameters(m) for m in model.camera_stream_modules()),
                            "radar": count_parameters(model.radar),
                            "regression": count_parameters(model.regression)}, "forward_ms": {}}
    prep_ms = {}
    for sensor, frame in frames.items():
        prep_ms[sensor] = _time(lambda s=sensor, f=frame: pre.prepare(s, f), repeat)
    out["preprocess_ms"] = prep_ms
    batches = {s: pre.collate(s, [pre.prepare(s, f)]) for s, f in frames.items()}
    for threads in (2, 1):
        torch.set_num_threads(threads)
        per = {}
        with torch.inference_mode():
            for sensor, batch in batches.items():
                per[sensor] = _time(lambda s=sensor, b=batch: model({s: b}), repeat)
        out["forward_ms"][f"{threads}_threads"] = per
    torch.set_num_threads(2)
    return out


def bench_train_step(name: str, batch: int, repeat: int, points: int, threads: int) -> float:
    """One optimiser step with all six sensors at the given batch size, in ms."""
    cfg = preset(name)
    torch.manual_seed(0)
    torch.set_num_threads(threads)
    sensors = default_sensors().subset(paper_sensors())
    model = UnLoc(cfg, sensors).train()
    loss_fn = PoseLoss()
    opt = torch.optim.Adam([*model.parameters(), *loss_fn.parameters()], lr=1e-4, weight_decay=5e-4)
    pre = Preprocessor(cfg)
    sets = [dummy_frames(cfg, points, seed=i) for i in range(batch)]
    batches = {}
    for sensor in sensors:
        kind = sensors.modality_of(sensor)
        batches[sensor] = pre.collate(sensor, [pre.prepare(sensor, fs[kind]) for fs in sets])
    t_true = torch.randn(batch, 3)
    q_true = torch.randn(batch, 3) * 0.1

    def step() -> None:
        loss = loss_fn.total(model(batches), t_true, q_true)
        opt.zero_grad()
        loss.backward()
        opt.step()

    ms = _time(step, repeat)
    torch.set_num_threads(2)
    return ms


def bench_sparse(points: int, repeat: int) -> dict:
    """The paper preset's sparse stack (CB + 4 CBD) at 1 thread, and spconv on the same input if present."""
    cfg = preset("paper")
    torch.manual_seed(0)
    torch.set_num_threads(1)
    model = UnLoc(cfg).eval()
    pre = Preprocessor(cfg)
    frame = dummy_frames(cfg, points)["lidar"]
    b = pre.collate("velodyne_left", [pre.prepare("velodyne_left", frame)])
    lidar = model.lidar
    with torch.inference_mode():
        x0 = lidar.voxelize(lidar.point_mlp(b.tensors["features"]), b.tensors["coords"], 1)

        def stack() -> None:
            x0.cache.clear()  # a new scan needs new rulebooks: time building them too
            x = lidar.cb(x0)
            for blk in lidar.cbd:
                x = blk(x)

        ms = _time(stack, repeat)
    torch.set_num_threads(2)
    result = {"voxels": int(x0.features.shape[0]), "torch_rulebook_ms_1_thread": ms}
    if not spconv_available():
        result["spconv"] = "spconv not installed: comparison skipped"
    else:
        result["spconv"] = "spconv installed but no adapter is registered: comparison skipped"
    return result


def main() -> int:
    """Run the benchmarks and print (and optionally save) the figures."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", default="small,paper")
    ap.add_argument("--no-sparse", action="store_true", help="skip the paper preset's sparse-stack timing")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--points", type=int, default=20000, help="points in the dummy LiDAR scan")
    ap.add_argument("--train-batch", type=int, default=6)
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args()
    report: dict = {"torch": torch.__version__, "points": args.points, "presets": {}}
    for name in [p.strip() for p in args.presets.split(",") if p.strip()]:
        print(f"[{name}] forward per stream ...", file=sys.stderr, flush=True)
        entry = bench_forward(name, args.repeat if name == "small" else 1, args.points)
        if name == "small":
            print(f"[{name}] training step, batch {args.train_batch}, six sensors ...", file=sys.stderr,
                  flush=True)
            entry["train_step_ms"] = {
                f"{th}_threads": bench_train_step(name, args.train_batch, args.repeat, args.points, th)
                for th in (2, 1)
            }
        report["presets"][name] = entry
    if not args.no_sparse:
        print("[paper] sparse stack at 1 thread ...", file=sys.stderr, flush=True)
        report["sparse"] = bench_sparse(args.points, 1)
    print(f"torch {report['torch']}, dummy LiDAR scan of {args.points} points, batch 1, median of runs")
    for name, e in report["presets"].items():
        print(f"\npreset {name}: {e['params']['total']:,d} parameters "
              f"(lidar {e['params']['lidar']:,d}, camera {e['params']['camera']:,d}, "
              f"radar {e['params']['radar']:,d}, regression {e['params']['regression']:,d})")
        prep = ", ".join(f"{k} {v:.1f}" for k, v in e["preprocess_ms"].items())
        print(f"  preprocess ms: {prep}")
        for th, per in e["forward_ms"].items():
            times = ", ".join(f"{k} {v:.1f}" for k, v in per.items())
            print(f"  forward ms ({th.replace('_', ' ')}): {times}")
        for th, ms in e.get("train_step_ms", {}).items():
            print(f"  training step ms (batch {args.train_batch}, six sensors, {th.replace('_', ' ')}): "
                  f"{ms:.0f}")
    if "sparse" in report:
        sp = report["sparse"]
        print(f"\nsparse stack CB+4xCBD (paper preset, {sp['voxels']} voxels, 1 thread): "
              f"{sp['torch_rulebook_ms_1_thread']:.0f} ms; {sp['spconv']}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
