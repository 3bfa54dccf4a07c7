"""The GPU check: one run that says how fast UnLoc trains on this machine's accelerator.

With CUDA (the `paper` preset, every sensor, batch 6):

1. the training step on batches already on the device (model only: forward + backward + Adam), in fp32
   and under autocast (bf16 where the card has it, else fp16 with loss scaling): samples/s;
2. the same step fed the way `unloc train` feeds it (prepared samples collated, pinned and copied
   without blocking in a thread ahead of the network, through `Trainer.train_epoch`): samples/s;
3. the data pipeline from MCAP: a synthetic drive with every sensor read, decoded and preprocessed by
   `SampleFeeder` worker processes, samples/s, against the model-only step (goal >= 0.9);
4. the memory peak of the step (GPU: max allocated; CPU: peak RSS);
5. the first sparse convolution of the LiDAR stream on a scan: the reference rulebook backend, the
   gather–GEMM–scatter backend and a dense conv3d of the same layer on the densified grid, fwd + bwd.

Without CUDA it runs the same on the CPU at the `small` preset (`--tiny`: the tests' network), so it is
tested; the device is named in the output.

    .venv/bin/python tools/bench/gpu.py                        # paper on a GPU, small on the CPU
    .venv/bin/python tools/bench/gpu.py --preset paper --batch 6 --steps 10 --json gpu.json
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from tools.bench.model import _time  # noqa: E402
from tools.fixtures.sample_mcap import TINY_CONFIG, write_drive  # noqa: E402
from unloc_core.config import ModelConfig, preset  # noqa: E402
from unloc_core.model import UnLoc  # noqa: E402
from unloc_core.normalize import PoseNormalizer  # noqa: E402
from unloc_core.preprocess import Preprocessor  # noqa: E402
from unloc_core.summary import dummy_frames  # noqa: E402
from unloc_core.trainer import Trainer, TrainSample, TrainSettings  # noqa: E402
from unloc_stream.batch.background import Prefetch  # noqa: E402
from unloc_stream.rig import default_sensors, paper_sensors  # noqa: E402

PAPER_SENSORS = paper_sensors()
SENSOR_SET = default_sensors().subset(PAPER_SENSORS)


def _synced(fn, device: torch.device):
    """fn followed by a device synchronisation, so that wall time covers the queued GPU work."""
    def run() -> None:
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
    return run


def _samples(cfg: ModelConfig, n: int, points: int) -> list[TrainSample]:
    pre = Preprocessor(cfg)
    out = []
    for i in range(n):
        frames = dummy_frames(cfg, points, seed=i)
        inputs = {s: pre.prepare(s, frames[SENSOR_SET.modality_of(s)]) for s in PAPER_SENSORS}
        out.append(TrainSample(inputs, np.array([10.0 * i, 2.0 * i, 0.0]), np.array([0.0, 0.0, 0.0, 1.0])))
    return out


def _trainer(cfg: ModelConfig, samples: list[TrainSample], batch: int, precision: str,
             device: torch.device) -> Trainer:
    torch.manual_seed(0)
    norm = PoseNormalizer.fit(np.stack([s.position for s in samples]))
    return Trainer(UnLoc(cfg, SENSOR_SET), Preprocessor(cfg), norm, list(PAPER_SENSORS),
                   TrainSettings(batch_size=batch, precision=precision), device)


def bench_step(cfg: ModelConfig, batch: int, steps: int, points: int, precision: str,
               device: torch.device) -> dict[str, float]:
    """Model-only step and the fed step (train_epoch) in samples/s, and the step's memory peak (MB)."""
    samples = _samples(cfg, batch, points)
    trainer = _trainer(cfg, samples, batch, precision, device)
    rows = list(range(batch))
    batches = trainer._batch_inputs(samples, rows)
    targets = trainer._targets(samples)
    wanted = {s: (targets.t[have].to(device), targets.logq[have].to(device), 1.0)
              for s, (_, have) in batches.items()}
    net_in = {s: b for s, (b, _) in batches.items()}
    trainer.model.train()

    def step() -> None:
        trainer.optimizer.zero_grad(set_to_none=True)
        trainer.precision.backward(trainer.net(net_in, wanted))
        trainer.precision.unscale(trainer.optimizer)
        trainer.precision.step(trainer.optimizer)

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    model_ms = _time(_synced(step, device), steps)
    peak = (torch.cuda.max_memory_allocated() / 2**20 if device.type == "cuda"
            else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
    # `steps` optimiser steps of the same samples, fed as `unloc train` feeds them (a thread ahead).
    trainer.ahead = lambda it: Prefetch(it, depth=2, name="train-inputs")
    epoch = samples * steps
    trainer.train_epoch(samples[:batch])  # warm-up
    fed_ms = _time(_synced(lambda: trainer.train_epoch(epoch), device), 1, warmup=0) / steps
    return {"model_step_samples_per_s": batch * 1000.0 / model_ms,
            "fed_step_samples_per_s": batch * 1000.0 / fed_ms, "memory_peak_mb": peak}


def bench_pipeline(cfg: ModelConfig, samples: int, workers: int, image_size: int) -> float:
    """Samples/s of reading, decoding and preprocessing a synthetic drive with every sensor (MCAP)."""
    from unloc_stream.batch.samples import PrepareFactory, SampleFeeder, read_samples

    with tempfile.TemporaryDirectory(prefix="unloc-bench-gpu-") as tmp:
        path = write_drive(Path(tmp) / "drive.mcap", n_samples=samples, sensors=PAPER_SENSORS,
                           image_size=image_size)
        groups = read_samples(path)
        feeder = SampleFeeder(path, groups, PAPER_SENSORS, PrepareFactory(cfg.to_dict()), workers)
        try:
            got, start = 0, 0.0
            for _group, inputs in feeder:
                got += 1
                if got == 1:  # from the first sample on: not the start of the processes
                    start = time.perf_counter()
                elif not inputs:
                    raise SystemExit("the synthetic drive has a sample without inputs")
            seconds = time.perf_counter() - start
        finally:
            feeder.close()
    return (got - 1) / seconds if seconds > 0 and got > 1 else math.nan


def bench_sparse(cfg: ModelConfig, points: int, repeat: int, device: torch.device, dense: bool = True
                 ) -> dict[str, float]:
    """fwd + bwd of the LiDAR stream's first convolution: both sparse backends and a dense conv3d."""
    import torch.nn.functional as F

    from unloc_core.sparse import SparseTensor

    torch.manual_seed(0)
    model = UnLoc(cfg, SENSOR_SET).to(device)
    pre = Preprocessor(cfg)
    scan = dummy_frames(cfg, points)["lidar"]
    b = pre.collate("velodyne_left", [pre.prepare("velodyne_left", scan)])
    b = b.to(device)
    lidar = model.lidar
    with torch.no_grad():
        x0 = lidar.voxelize(lidar.point_mlp(b.tensors["features"]), b.tensors["coords"], 1)
    conv = lidar.cb.stream_a.conv1
    weight = conv.weight.detach().clone().requires_grad_(True)
    out: dict[str, float] = {"voxels": float(len(x0.features)), "channels_in": float(weight.shape[1]),
                             "channels_out": float(weight.shape[0])}
    for name in ("torch", "gather_scatter"):
        from unloc_core.sparse import get_backend

        backend = get_backend(name)

        def run(backend=backend) -> None:
            feats = x0.features.detach().requires_grad_(True)
            x = SparseTensor(feats, x0.indices, x0.spatial_shape, 1, x0.keys)  # a fresh rulebook each time
            y = backend.conv(x, weight, None, conv.stride, conv.padding, conv.subm)
            y.features.sum().backward()

        out[f"sparse_{name}_ms"] = _time(_synced(run, device), repeat, warmup=2)
    out["dense_grid_cells"] = float(math.prod(x0.spatial_shape))
    if not dense:
        return out
    grid = x0.dense().detach()

    def run_dense() -> None:
        x = grid.clone().requires_grad_(True)
        F.conv3d(x, weight, None, stride=conv.stride, padding=conv.padding).sum().backward()

    out["dense_conv3d_ms"] = _time(_synced(run_dense, device), repeat, warmup=2)
    return out


def autocast_precision(device: torch.device) -> str:
    """bf16 where the device computes in it (recent GPUs, CPUs), else fp16."""
    if device.type == "cuda" and not torch.cuda.is_bf16_supported():
        return "fp16"
    return "bf16"


def main(argv: list[str] | None = None) -> dict[str, object]:
    """Run every measurement; print a table and one JSON object; returns it."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=("small", "paper"), default=None,
                        help="network size (default: paper on a GPU, small on the CPU)")
    parser.add_argument("--tiny", action="store_true", help="the tests' tiny network (a quick CPU check)")
    parser.add_argument("--batch", type=int, default=6, help="samples per step (default 6, the paper's)")
    parser.add_argument("--steps", type=int, default=5, help="timed steps per figure (default 5)")
    parser.add_argument("--points", type=int, default=30000, help="LiDAR points per scan (default 30000)")
    parser.add_argument("--pipeline-samples", type=int, default=24, help="samples of the MCAP drive")
    parser.add_argument("--workers", type=int, default=4, help="decoder processes of the pipeline")
    parser.add_argument("--image-size", type=int, default=None,
                        help="side of the drive's camera images (default 512 on a GPU, 96 on the CPU)")
    parser.add_argument("--device", default="auto", help="auto (cuda when present), cpu or cuda")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    parser.add_argument("--sparse-only", action="store_true",
                        help="only the sparse convolution figures (the paper preset's grid on a CPU)")
    parser.add_argument("--no-dense", action="store_true",
                        help="leave out the dense conv3d (minutes on a CPU at the paper preset's grid)")
    args = parser.parse_args(argv)
    if args.batch < 2 or args.steps < 1:
        parser.error("--batch must be >= 2 and --steps >= 1")
    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                          ("cpu" if args.device == "auto" else args.device))
    name = args.preset or ("paper" if device.type == "cuda" else "small")
    cfg = preset("small", **TINY_CONFIG) if args.tiny else preset(name)
    label = "tiny (tests)" if args.tiny else name
    card = (torch.cuda.get_device_name(device) if device.type == "cuda"
            else f"CPU, {torch.get_num_threads()} threads")
    low = autocast_precision(device)
    result: dict[str, object] = {"device": card, "preset": label, "batch": args.batch,
                                 "torch": torch.__version__}
    if args.sparse_only:
        result["sparse_conv"] = bench_sparse(cfg, args.points, max(5, args.steps), device, not args.no_dense)
        print(json.dumps(result))
        return result
    result["fp32"] = bench_step(cfg, args.batch, args.steps, args.points, "fp32", device)
    result[low] = bench_step(cfg, args.batch, args.steps, args.points, low, device)
    image = args.image_size or (512 if device.type == "cuda" else 96)
    pipe = bench_pipeline(cfg, args.pipeline_samples, args.workers, image)
    result["pipeline_samples_per_s"] = pipe
    best = max(result["fp32"]["model_step_samples_per_s"], result[low]["model_step_samples_per_s"])
    result["pipeline_over_model_step"] = pipe / best
    result["sparse_conv"] = bench_sparse(cfg, args.points, max(5, args.steps), device, not args.no_dense)
    print(f"device: {card}; preset {label}; batch {args.batch}; every sensor ({', '.join(PAPER_SENSORS)})")
    print("| precision | model-only step (samples/s) | fed by train_epoch (samples/s) | memory peak (MB) |")
    print("|---|---|---|---|")
    for key in ("fp32", low):
        r = result[key]
        print(f"| {key} | {r['model_step_samples_per_s']:.2f} | {r['fed_step_samples_per_s']:.2f} | "
              f"{r['memory_peak_mb']:.0f} |")
    print(f"data pipeline from MCAP ({args.workers} workers, {image}² images): {pipe:.2f} samples/s = "
          f"{result['pipeline_over_model_step']:.2f}× the fastest model-only step")
    sp = result["sparse_conv"]
    print(f"first sparse conv ({sp['voxels']:.0f} voxels, {sp['channels_in']:.0f}→"
          f"{sp['channels_out']:.0f} ch, "
          f"fwd+bwd): rulebook {sp['sparse_torch_ms']:.2f} ms, gather-GEMM-scatter "
          f"{sp['sparse_gather_scatter_ms']:.2f} ms, dense conv3d over {sp['dense_grid_cells']:.0f} cells "
          f"{sp.get('dense_conv3d_ms', math.nan):.2f} ms")
    text = json.dumps(result)
    print(text)
    if args.json is not None:
        args.json.write_text(text + "\n")
    return result


if __name__ == "__main__":
    main()
