"""Run `torchrun -m unloc_stream ...` from a test: bounded, and every process it started killed on timeout."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path


def run_torchrun(nproc: int, args: list[str], timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    """`torchrun --standalone --nproc-per-node N -m unloc_stream ARGS` with one torch thread per process;
    the launcher and its ranks run in their own process group, killed whole if it outlasts `timeout`."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).parents[1])}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(nproc),
           "-m", "unloc_stream", *args]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        raise AssertionError(f"torchrun did not finish in {timeout} s: {err[-2000:]}") from None
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)
