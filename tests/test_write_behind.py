"""WriteBehindFile: bytes in order through a bounded queue, errors raised back, MCAP files as direct ones."""

from __future__ import annotations

import hashlib
import os
import random
import subprocess
import sys
from pathlib import Path

import pytest

from unloc_stream.mcap import foxglove_msgs as fm
from unloc_stream.mcap.write_behind import WriteBehindFile
from unloc_stream.mcap.writer import McapWriter


def test_bytes_arrive_in_order_through_a_small_queue(tmp_path: Path) -> None:
    rng = random.Random(0)
    pieces = [os.urandom(rng.randrange(0, 5000)) for _ in range(300)]
    out = WriteBehindFile(tmp_path / "f.bin", max_pending=8192)  # writes wait for the thread often
    for k, p in enumerate(pieces):
        assert out.write(p if k % 3 else bytearray(p)) == len(p)
    assert out.tell() == sum(map(len, pieces))
    out.drain()
    assert (tmp_path / "f.bin").stat().st_size == out.tell()
    out.close()
    assert out.closed
    assert (tmp_path / "f.bin").read_bytes() == b"".join(pieces)
    with pytest.raises(ValueError):
        out.write(b"late")


def test_a_caller_buffer_changed_after_write_does_not_change_the_file(tmp_path: Path) -> None:
    buf = bytearray(b"a" * 100_000)
    out = WriteBehindFile(tmp_path / "f.bin")
    out.write(buf)
    buf[:] = b"b" * 100_000
    out.close()
    assert (tmp_path / "f.bin").read_bytes() == b"a" * 100_000


CHILD = r"""
import resource, signal, sys
from unloc_stream.mcap.write_behind import WriteBehindFile
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, resource.RLIM_INFINITY))
out = WriteBehindFile(sys.argv[1])
try:
    for _ in range(100):
        out.write(b"x" * 10_000)
    out.close()
except OSError as exc:
    print("failed:", exc.strerror)
    sys.exit(3)
"""


def test_a_failed_write_is_raised_from_a_later_call(tmp_path: Path) -> None:
    result = subprocess.run([sys.executable, "-c", CHILD, str(tmp_path / "f.bin")],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 3, result.stderr
    assert result.stdout.strip() == "failed: File too large"


def test_mcap_written_behind_equals_the_direct_one(tmp_path: Path) -> None:
    digests = []
    for behind in (False, True):
        path = tmp_path / f"{behind}.mcap"
        with McapWriter(path, flush_interval_s=None, chunk_size=40_000, write_behind=behind) as w:
            for i in range(200):
                msg = fm.compressed_image(bytes([i]) * 3000, "png", i, "r")
                w.write("/radar", fm.COMPRESSED_IMAGE, msg, i)
        digests.append(hashlib.sha256(path.read_bytes()).hexdigest())
    assert digests[0] == digests[1]
    with pytest.raises(Exception, match="write_behind needs size-only chunks"):
        McapWriter(tmp_path / "x.mcap", flush_interval_s=1.0, write_behind=True)
    assert not list(tmp_path.glob("x.mcap*"))
