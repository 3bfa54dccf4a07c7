"""`torchrun --nproc-per-node 2 -m unloc_stream train`: two gloo processes train what one process trains with
the same global batch, and a run started with two processes resumes in one."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from torchrun_helpers import run_torchrun

from tools.fixtures.sample_mcap import TINY_CONFIG, write_drive
from unloc_core.checkpoint import load_checkpoint
from unloc_core.config import preset
from unloc_core.model import UnLoc
from unloc_stream.cli.main import main

LR = 1e-3


def _weights(model: torch.nn.Module) -> torch.Tensor:
    values = model.state_dict().values()
    return torch.cat([v.detach().float().flatten() for v in values if v.is_floating_point()])


@pytest.mark.timeout(240)
def test_two_gloo_processes_equal_one_and_resume_with_one(tmp_path: Path) -> None:
    # LiDAR only: its stream draws no random numbers (slot attention's initial slots do, per process),
    # and frozen batch norms make a step independent of how its rows are split.
    drive = write_drive(tmp_path / "l.mcap", n_samples=8, sensors=("velodyne_left",))
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY_CONFIG))
    common = [str(drive), "--batch-size", "4", "--lr", str(LR), "--workers", "0",
              "--threads", "1", "--cache-dir", str(tmp_path / "cache"), "--holdout-every", "0", "--frames",
              "samples", "--no-map", "--batch-norm", "frozen", "-q"]
    size = ["--config", str(cfg)]
    assert main(["train", *common, *size, "-o", str(tmp_path / "one.pt"), "--epochs", "2"]) == 0

    run = run_torchrun(2, ["train", *common, *size, "-o", str(tmp_path / "two.pt"), "--epochs", "1"], 180)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "2 processes (gloo, batch norm frozen" in run.stdout
    assert run.stdout.count("epoch 1/1") == 1  # rank 0 alone reports
    # The run of two processes continues in one (the batches depend on the seed and epoch only).
    assert main(["train", *common, "-o", str(tmp_path / "two.pt"), "--epochs", "2", "--resume"]) == 0

    one, two = load_checkpoint(tmp_path / "one.pt"), load_checkpoint(tmp_path / "two.pt")
    for a, b in zip(one.meta["history"], two.meta["history"], strict=True):
        assert b["samples"] == a["samples"] == 8
        assert b["loss"] == pytest.approx(a["loss"], rel=1e-5)
    torch.manual_seed(0)
    start = _weights(UnLoc(preset("small", **TINY_CONFIG)))
    w1, w2 = _weights(one.build_model()), _weights(two.build_model())
    moved = (w1 - start).abs()
    diff = (w1 - w2).abs()
    steps = 4
    # The gradients agree to float32 rounding (the two halves are summed in another order); Adam divides
    # each gradient element by its own RMS, so an element whose gradient is at rounding level may step
    # another way: at most 2 lr per step. Everything else agrees far closer than it moved.
    assert float(diff.max()) <= 2 * LR * steps
    trained = moved > 1e-4
    assert int(trained.sum()) > 10_000
    close = diff[trained] <= 1e-2 * moved[trained]
    assert float(close.float().mean()) > 0.99


def test_batch_norm_modes_follow_the_backend() -> None:
    from unloc_core.data_parallel import batchnorm_mode

    assert batchnorm_mode("auto", "nccl") == "sync"
    assert batchnorm_mode("auto", "gloo") == batchnorm_mode("auto", "") == "local"
    assert batchnorm_mode("frozen", "gloo") == "frozen" and batchnorm_mode("sync", "nccl") == "sync"
    with pytest.raises(ValueError, match="the gloo backend cannot synchronise"):
        batchnorm_mode("sync", "gloo")
