"""Freed heap memory is kept for the next frame: decoding camera-sized PNGs then faults in no pages."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

PROBE = """
import resource, sys
from unloc_stream.datasets import heap
retained = heap.retain_freed_memory() if sys.argv[1] == "retain" else None
import cv2, numpy as np
from unloc_stream.mcap import foxglove_msgs as fm
from unloc_stream.datasets.png_gray import decode_png_gray
rng = np.random.default_rng(0)
sizes = ((960, 1280), (1024, 1024), (400, 3779))
pngs = [cv2.imencode(".png", rng.integers(0, 64, s, dtype=np.uint8))[1].tobytes() for s in sizes]
def frames():
    for data in pngs:
        fm.raw_image(decode_png_gray(data, "x.png"), "mono8", 1, "x").SerializeToString()
frames()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    frames()
print(retained, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def faults(mode: str) -> tuple[str, int]:
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    retained, count = out.stdout.split()
    return retained, int(count)


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the settings are glibc's")
def test_retained_memory_is_reused_without_page_faults():
    retained, kept = faults("retain")
    _, default = faults("default")
    assert retained == "True"
    # 15 frames of 0.5-1.5 MB: glibc's defaults fault in every frame's buffers again (~3,700 pages each)
    assert default > 5000
    assert kept < default / 20
