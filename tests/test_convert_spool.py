"""The decoded frames' hand-off through /dev/shm: same bytes as the pipe, nothing left behind."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tools.fixtures.oxford_sequence import write_oxford_sequence  # noqa: E402
from unloc_stream.cli.main import main  # noqa: E402
from unloc_stream.datasets import spool  # noqa: E402
from unloc_stream.datasets.base import ConvertOptions  # noqa: E402
from unloc_stream.datasets.decoding import DecodeResult, Skipped, decode_ordered  # noqa: E402
from unloc_stream.datasets.oxford import OxfordDataset  # noqa: E402

pytestmark = pytest.mark.skipif(not spool.SHM_ROOT.is_dir(), reason="no /dev/shm")


def _ours() -> set[str]:
    return {p.name for p in spool.SHM_ROOT.glob(f"{spool.PREFIX}{os.getpid()}-*")}


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    root = tmp_path_factory.mktemp("spool") / "seq"
    write_oxford_sequence(
        root, duration_s=0.6, sensors=("radar", "velodyne_left", "mono_left"), with_gps=False
    )
    return root


def test_spooled_results_equal_the_piped_ones_and_leave_no_files(seq):
    frames = OxfordDataset(seq, ConvertOptions()).list().frames
    piped = list(decode_ordered(frames, 2, False, window=16, chunk=4, use_spool=False))
    spooled = list(decode_ordered(frames, 2, False, window=16, chunk=4, use_spool=True))
    assert len(piped) == len(spooled) == len(frames)
    for a, b in zip(piped, spooled, strict=True):
        assert [(t, s, bytes(d), lt) for t, s, d, lt in a.messages] == [
            (t, s, bytes(d), lt) for t, s, d, lt in b.messages
        ]
        assert any(isinstance(d, memoryview) for _, _, d, _ in b.messages)
    assert _ours() == set()


def test_spool_falls_back_to_the_results_when_it_cannot_write(tmp_path):
    results = [DecodeResult(3, [("/a", "s", b"abc", 1)]), Skipped("bad"), DecodeResult(0, [])]
    assert spool.spool(results, str(tmp_path / "missing")) is results  # cannot create: the pipe instead
    (tmp_path / spool.FREE).mkdir()
    item = spool.spool(results, str(tmp_path))
    assert isinstance(item, spool.Spooled) and item.size == 3 and Path(item.path).stat().st_size == 3
    back = spool.Unspooler().take(item)
    assert bytes(back[0].messages[0][2]) == b"abc" and back[1] == Skipped("bad") and back[2].messages == []
    empty = spool.spool([DecodeResult(1, [("/e", "s", b"", 1)]), Skipped("bad")], str(tmp_path))
    assert empty.size == 0
    assert spool.Unspooler().take(empty) == [DecodeResult(1, [("/e", "s", b"", 1)]), Skipped("bad")]


def test_a_message_in_parts_is_spooled_as_one_and_joined_for_the_pipe(tmp_path):
    parts = (b"head", memoryview(bytes(range(200))), b"")
    whole = b"head" + bytes(range(200))
    item = spool.spool([DecodeResult(1, [("/a", "s", parts, 1), ("/b", "s", b"xy", 2)])], str(tmp_path))
    assert isinstance(item, spool.Spooled) and item.size == len(whole) + 2
    taken = spool.Unspooler().take(item)
    assert [(t, bytes(d)) for t, _, d, _ in taken[0].messages] == [("/a", whole), ("/b", b"xy")]
    joined = DecodeResult(1, [("/a", "s", parts, 1)]).joined()
    assert joined.messages == [("/a", "s", whole, 1)]


def test_files_are_reused_only_once_no_message_refers_to_them(tmp_path):
    folder = str(tmp_path)
    (tmp_path / spool.FREE).mkdir()
    unspooler = spool.Unspooler()
    big = [DecodeResult(1, [("/a", "s", bytes([7]) * 5000, 1), ("/b", "s", b"xyz", 2)])]
    first = spool.spool(big, folder)
    kept = unspooler.take(first)[0].messages[0][2]  # a view still in use: its file must not be reused
    second = spool.spool([DecodeResult(1, [("/c", "s", b"second", 3)])], folder)
    assert second.path != first.path
    got = unspooler.take(second)
    assert bytes(got[0].messages[0][2]) == b"second"
    del got
    unspooler.recycle()
    assert os.listdir(tmp_path / spool.FREE) == [Path(second.path).name]
    third = spool.spool([DecodeResult(1, [("/d", "s", b"3rd", 4)])], folder)
    assert third.path == second.path and third.size == 3  # overwritten in place
    assert bytes(unspooler.take(third)[0].messages[0][2]) == b"3rd"
    assert bytes(kept) == bytes([7]) * 5000
    del kept
    unspooler.recycle()
    fourth = spool.spool([DecodeResult(1, [("/e", "s", b"ab", 5), ("/f", "s", b"cd", 6)])], folder)
    assert fourth.path in (first.path, third.path) and fourth.size == 4
    msgs = unspooler.take(fourth)[0].messages
    assert [bytes(d) for _, _, d, _ in msgs] == [b"ab", b"cd"]


def test_failed_and_killed_converters_leave_no_spool(seq, tmp_path):
    code = "import os; print(os.getpid())"
    dead = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    stale = spool.SHM_ROOT / f"{spool.PREFIX}{int(dead.stdout)}-test"
    recent = spool.SHM_ROOT / f"{spool.PREFIX}{int(dead.stdout)}-recent"
    for d in (stale, recent):
        d.mkdir()
        (d / "1-0").write_bytes(b"x" * 100)
    old = time.time() - spool.STALE_S - 60
    os.utime(stale, (old, old))
    try:
        bad = tmp_path / "seq"
        subprocess.run(["cp", "-r", str(seq), str(bad)], check=True)
        victim = sorted((bad / "mono_left").glob("*.png"))[-1]
        victim.write_bytes(victim.read_bytes()[:100])
        jobs = ["--jobs", "2", "--quiet"]
        assert main(["convert", "oxford", str(bad), "-o", str(tmp_path / "o.mcap"), *jobs]) == 2
        assert not stale.exists()  # swept: its converter is gone and it was untouched for long
        assert recent.exists()  # kept: its process may live in another PID namespace
    finally:
        shutil.rmtree(stale, ignore_errors=True)
        shutil.rmtree(recent, ignore_errors=True)
    assert _ours() == set()
    assert main(["convert", "oxford", str(seq), "-o", str(tmp_path / "ok.mcap"), *jobs]) == 0
    assert _ours() == set()


def test_a_write_that_fails_midway_falls_back_and_leaves_no_file(tmp_path):
    """A full tmpfs, imitated by a file-size limit: the results come back unchanged, no file is left."""
    code = f"""
import resource, signal, sys
sys.path.insert(0, {str(ROOT)!r})
from unloc_stream.datasets import spool
from unloc_stream.datasets.decoding import DecodeResult
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (1000, 1000))
results = [DecodeResult(1, [("/a", "s", bytes(600), 1)]), DecodeResult(1, [("/b", "s", bytes(600), 2)])]
print(spool.spool(results, {str(tmp_path)!r}) is results)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"
    assert list(tmp_path.iterdir()) == []
