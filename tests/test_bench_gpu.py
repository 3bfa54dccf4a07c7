"""tools/bench/gpu.py runs on the CPU (no device here) and reports every figure, finite and named."""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch

from tools.bench import gpu


def test_the_gpu_check_runs_on_the_cpu_and_reports_every_figure(tmp_path: Path, capsys, one_torch_thread
                                                                ) -> None:
    out = tmp_path / "gpu.json"
    result = gpu.main(["--tiny", "--device", "cpu", "--batch", "2", "--steps", "1", "--points", "1500",
                       "--pipeline-samples", "4", "--workers", "1", "--json", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    assert result["device"] == f"CPU, {torch.get_num_threads()} threads"
    assert result["preset"] == "tiny (tests)"
    for precision in ("fp32", "bf16"):
        figures = result[precision]
        assert set(figures) == {"model_step_samples_per_s", "fed_step_samples_per_s", "memory_peak_mb"}
        assert all(math.isfinite(v) and v > 0 for v in figures.values())
    assert result["pipeline_samples_per_s"] > 0
    assert result["pipeline_over_model_step"] == result["pipeline_samples_per_s"] / max(
        result["fp32"]["model_step_samples_per_s"], result["bf16"]["model_step_samples_per_s"])
    sparse = result["sparse_conv"]
    assert sparse["voxels"] > 100 and sparse["dense_grid_cells"] > sparse["voxels"]
    assert all(sparse[k] > 0 for k in ("sparse_torch_ms", "sparse_gather_scatter_ms", "dense_conv3d_ms"))
    text = capsys.readouterr().out
    assert "| fp32 |" in text and "| bf16 |" in text and "data pipeline from MCAP" in text
