"""Crash safety and damage: partial files, a killed writer, truncated, flipped, empty and foreign files."""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap_chunks import chunk_offsets

import unloc_stream.cli.main as cli
from unloc_stream.errors import UnlocError
from unloc_stream.mcap import foxglove_msgs as fm
from unloc_stream.mcap.reader import McapReader, decode
from unloc_stream.mcap.writer import McapWriter

T0 = 1547131046353776000

CHILD = r"""
import sys, time
from unloc_stream.mcap import foxglove_msgs as fm
from unloc_stream.mcap.writer import McapWriter
w = McapWriter(sys.argv[1], flush_interval_s=1.0)
i = 0
while True:
    ts = 1547131046353776000 + i * 10_000_000
    w.write("/gps/ins", fm.POSE_IN_FRAME, fm.pose_in_frame(ts, "world", (i, 0, 0), (0, 0, 0, 1)), ts)
    print(i, time.monotonic(), flush=True)
    i += 1
    time.sleep(0.01)
"""


def run_info(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    code = cli.main(["info", *args])
    out, err = capsys.readouterr()
    return code, out, err


def write_images(path: Path, n: int, size: int = 30_000) -> list[bytes]:
    """n incompressible CompressedImages, one chunk each (chunk_size below one message)."""
    rng = np.random.default_rng(5)
    blobs = [rng.integers(0, 256, size, dtype=np.uint8).tobytes() for _ in range(n)]
    with McapWriter(path, chunk_size=size // 2) as w:
        for i, blob in enumerate(blobs):
            w.write(
                "/radar",
                fm.COMPRESSED_IMAGE,
                fm.compressed_image(blob, "png", T0 + i * 250_000_000, "radar"),
                T0 + i * 250_000_000,
            )
    return blobs


def test_partial_file_is_renamed_on_close_and_removed_on_error_or_abort(tmp_path: Path) -> None:
    path = tmp_path / "out.mcap"
    with McapWriter(path) as w:
        w.write("/gps/ins", fm.POSE_IN_FRAME, fm.pose_in_frame(T0, "world", (0, 0, 0), (0, 0, 0, 1)), T0)
        assert w.partial == tmp_path / "out.mcap.partial" and w.partial.exists() and not path.exists()
    assert path.exists() and not w.partial.exists()
    with pytest.raises(UnlocError, match="writer is closed"):
        w.write("/gps/ins", fm.POSE_IN_FRAME, fm.pose_in_frame(T0, "world", (0, 0, 0), (0, 0, 0, 1)), T0)

    failed = tmp_path / "failed.mcap"
    with pytest.raises(RuntimeError, match="boom"), McapWriter(failed) as w:
        w.write("/gps/ins", fm.POSE_IN_FRAME, fm.pose_in_frame(T0, "world", (0, 0, 0), (0, 0, 0, 1)), T0)
        raise RuntimeError("boom")
    aborted = McapWriter(tmp_path / "aborted.mcap")
    aborted.write("/gps/ins", fm.POSE_IN_FRAME, fm.pose_in_frame(T0, "world", (0, 0, 0), (0, 0, 0, 1)), T0)
    aborted.abort()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.mcap"]


def test_writer_refuses_missing_or_read_only_directory(tmp_path: Path) -> None:
    with pytest.raises(UnlocError) as missing:
        McapWriter(tmp_path / "nope" / "x.mcap")
    assert (
        str(missing.value)
        == f"{tmp_path / 'nope' / 'x.mcap'}: cannot write: directory {tmp_path / 'nope'} does not exist"
    )
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(
            UnlocError, match=rf"^{ro / 'x.mcap'}: cannot write: directory {ro} is read-only$"
        ):
            McapWriter(ro / "x.mcap")
        assert list(ro.iterdir()) == []
    finally:
        ro.chmod(0o755)


def test_open_chunk_is_flushed_after_the_interval_even_when_no_message_follows(tmp_path: Path) -> None:
    path = tmp_path / "slow.mcap"
    w = McapWriter(path, flush_interval_s=0.2)
    try:
        for i in range(3):
            w.write(
                "/gps/ins",
                fm.POSE_IN_FRAME,
                fm.pose_in_frame(T0 + i, "world", (i, 0, 0), (0, 0, 0, 1)),
                T0 + i,
            )
        deadline = time.monotonic() + 5.0
        while True:
            with McapReader(w.partial, tolerate_damage=True) as r:
                got = [m.log_time_ns for m in r.messages()]
                damage = r.damage
            if got or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        assert got == [T0, T0 + 1, T0 + 2]
        assert damage is not None and "without a Footer record" in damage
    finally:
        w.abort()


def test_killed_writer_leaves_a_partial_file_readable_up_to_its_last_flushed_second(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "rec.mcap"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        lines = [proc.stdout.readline()]
        assert lines[0].split()[0] == "0"
        started = time.monotonic()
        while time.monotonic() - started < 2.5:
            lines.append(proc.stdout.readline())
        killed_at = time.monotonic()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        lines += proc.stdout.read().splitlines()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    partial = tmp_path / "rec.mcap.partial"
    assert partial.exists() and not path.exists()
    # The child printed each index and the (system-wide monotonic) time after writing it.
    wrote_at = [float(line.split()[1]) for line in lines if line.strip()]
    written = len(wrote_at)
    with McapReader(partial, tolerate_damage=True) as r:
        assert not r.indexed
        msgs = list(r.messages())
        assert r.damage is not None and str(partial) in r.damage
    positions = [int(decode(m).position[0]) for m in msgs]
    assert positions == list(range(len(msgs)))  # an exact prefix, in order
    assert [m.log_time_ns for m in msgs] == [T0 + i * 10_000_000 for i in range(len(msgs))]
    # Everything written more than a second (plus scheduling slack) before the kill is in the file,
    # and at most one interval of messages (<= 100 at <= 100 Hz, plus the one closing a chunk) is lost.
    settled = sum(1 for t in wrote_at if t <= killed_at - 1.5)
    assert settled > 0 and len(msgs) >= settled, (settled, len(msgs))
    assert written - len(msgs) <= 102, (written, len(msgs))

    code, out, err = run_info(capsys, str(partial), "--json")
    assert code == 2
    report = json.loads(out)
    assert report["channels"][0]["topic"] == "/gps/ins" and report["channels"][0]["count"] == len(msgs)
    assert report["channels"][0]["last_ns"] == msgs[-1].log_time_ns
    assert err.count("\n") == 1 and err.startswith(f"unloc info: error: {partial}: ")
    assert "without a Footer record" in err or "truncated at byte" in err


def test_info_reports_channels_metadata_and_attachments(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "good.mcap"
    with McapWriter(path) as w:
        w.add_metadata("dataset", {"name": "oxford"})
        w.add_attachment("calib.txt", b"12345", "text/plain", T0)
        for i in range(5):
            ts = T0 + i * 20_000_000
            w.write("/gps/ins", fm.POSE_IN_FRAME, fm.pose_in_frame(ts, "world", (i, 0, 0), (0, 0, 0, 1)), ts)
    with McapReader(path) as r:
        sizes = [len(m.data) for m in r.messages()]
    code, out, err = run_info(capsys, str(path), "--json")
    assert code == 0 and err == ""
    d = json.loads(out)
    (ch,) = d["channels"]
    assert (ch["topic"], ch["schema"], ch["message_encoding"], ch["count"]) == (
        "/gps/ins",
        "foxglove.PoseInFrame",
        "protobuf",
        5,
    )
    assert ch["rate_hz"] == pytest.approx(50.0) and ch["bytes"] == sum(sizes)
    assert (ch["first_ns"], ch["last_ns"]) == (T0, T0 + 80_000_000)
    assert ch["first_utc"] == "2019-01-10T14:37:26.353776000Z"
    assert d["metadata"] == [
        {"name": "dataset", "data": {"name": "oxford"}, "offset": d["metadata"][0]["offset"]}
    ]
    assert [(a["name"], a["media_type"], a["size"]) for a in d["attachments"]] == [
        ("calib.txt", "text/plain", 5)
    ]
    assert d["damage"] is None and d["has_summary"] and d["duration_s"] == pytest.approx(0.08)
    code, out, err = run_info(capsys, str(path))
    assert code == 0
    assert "/gps/ins" in out and "50.000" in out and "2019-01-10T14:37:26.433776000Z" in out
    assert "calib.txt" in out and "dataset: name=oxford" in out


def test_truncated_file_streams_what_is_readable_then_names_the_offset(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "cut.mcap"
    blobs = write_images(path, 4)
    offsets = chunk_offsets(path)
    assert len(offsets) == 4
    last_at, last_len = offsets[-1]
    cut = last_at + last_len // 2
    path.write_bytes(path.read_bytes()[:cut])
    with McapReader(path) as r:
        assert not r.indexed
        got = []
        with pytest.raises(UnlocError) as exc:
            for m in r.messages():
                got.append(decode(m).data)
    assert got == blobs[:3]
    assert str(exc.value) == (
        f"{path}: truncated at byte {cut}: Chunk record at byte {last_at} needs "
        f"{last_len} bytes, {cut - last_at} remain"
    )
    code, out, err = run_info(capsys, str(path))
    assert code == 2
    assert err == f"unloc info: error: {exc.value}\n"
    assert f"readable up to byte {last_at} of {cut}" in out and "/radar" in out


def test_flipped_byte_is_a_crc_mismatch_naming_the_chunk(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "flip.mcap"
    write_images(path, 3)
    at, length = chunk_offsets(path)[1]
    data = bytearray(path.read_bytes())
    data[at + length // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    code, out, err = run_info(capsys, str(path))
    assert code == 2 and err.count("\n") == 1 and "/radar" in out
    assert err.startswith(f"unloc info: error: {path}: CRC mismatch in Chunk record at byte {at} ")
    # The summary at the file's end is intact, and info says so (the walk stopped at the chunk).
    assert f"summary:     present; readable up to byte {at} of {len(data)}" in out
    with McapReader(path) as r:
        assert r.indexed
        with pytest.raises(UnlocError, match=rf"^{path}: CRC mismatch in Chunk record at byte {at} "):
            list(r.messages())


def test_a_damaged_message_index_or_a_zeroed_opcode_is_named(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    good = tmp_path / "good.mcap"
    write_images(good, 3)
    at, _ = chunk_offsets(good)[1]
    data = good.read_bytes()
    index_at = at + 9 + struct.unpack_from("<Q", data, at + 1)[0]  # the chunk's first MessageIndex record
    assert data[index_at] == 0x07
    flipped = bytearray(data)
    flipped[index_at + 9 + 5] ^= 0xFF  # the byte length of its records: now runs past the record
    zeroed = bytearray(data)
    zeroed[at] = 0x00  # the chunk's opcode
    long = bytearray(data)
    struct.pack_into("<Q", long, at + 1, 10**12)  # a length past the end of a file of full length
    cases = (("index.mcap", flipped, f"malformed MessageIndex record at byte {index_at}"),
             ("zero.mcap", zeroed, f"malformed 0x00 record at byte {at}: opcode 0x00"),
             ("long.mcap", long, f"malformed Chunk record at byte {at}: its length {10**12} runs past"))
    for name, damaged, expected in cases:
        path = tmp_path / name
        path.write_bytes(bytes(damaged))
        code, _out, err = run_info(capsys, str(path))
        assert code == 2 and err.count("\n") == 1
        assert err.startswith(f"unloc info: error: {path}: {expected}"), err


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        (b"", "empty file (0 bytes), not an MCAP file"),
        (b"timestamp,x,y\n1,2,3\n", "not an MCAP file: bad magic at byte 0"),
        (b"\x89MCA", "truncated at byte 4, inside the MCAP magic"),
    ],
)
def test_info_on_empty_foreign_and_stub_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: bytes, expected: str
) -> None:
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    code, out, err = run_info(capsys, str(path))
    assert code == 2 and out == ""
    assert err.startswith(f"unloc info: error: {path}: {expected}") and err.count("\n") == 1


def test_info_refuses_a_pipe_without_waiting_for_a_writer(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                                          ) -> None:
    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)
    for path in (fifo, Path("/dev/zero")):
        code, out, err = run_info(capsys, str(path))  # would block on the FIFO, or read zeros forever
        assert code == 2 and out == "" and err.count("\n") == 1
        assert err.startswith(f"unloc info: error: {path}: not a regular file")


def test_info_command_line_exits_2_with_one_line_and_no_traceback(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    write_images(path, 2, size=5000)
    path.write_bytes(path.read_bytes()[:-30])
    result = subprocess.run(
        [sys.executable, "-m", "unloc_stream", "info", str(path)], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 2
    assert "Traceback" not in result.stderr and result.stderr.count("\n") == 1
    assert result.stderr.startswith(f"unloc info: error: {path}: ")


FAILING_CHILD = r"""
import os, resource, signal, sys
from unloc_stream.mcap import foxglove_msgs as fm
from unloc_stream.errors import UnlocError
from unloc_stream.mcap.writer import McapWriter
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, resource.RLIM_INFINITY))
try:
    extra = {"flush_interval_s": None, "write_behind": True} if sys.argv[2] == "behind" else {}
    with McapWriter(sys.argv[1], chunk_size=50_000, **extra) as w:
        for i in range(100):
            msg = fm.compressed_image(os.urandom(10_000), "png", i, "radar")
            w.write("/radar", fm.COMPRESSED_IMAGE, msg, i)
except UnlocError as exc:
    print(exc)
    sys.exit(2)
"""


@pytest.mark.parametrize("mode", ["direct", "behind"])
def test_writer_failing_half_way_leaves_no_file(tmp_path: Path, mode: str) -> None:
    """The file-size limit hits half way; with write_behind the writing thread's error comes back too."""
    path = tmp_path / "full.mcap"
    result = subprocess.run(
        [sys.executable, "-c", FAILING_CHILD, str(path), mode], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 2, result.stderr
    assert result.stdout.startswith(f"{path}.partial: write failed: File too large")
    assert list(tmp_path.iterdir()) == []


def test_damaged_summary_is_reported_and_the_reader_streams_instead(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "summary.mcap"
    blobs = write_images(path, 2, size=2000)
    data = bytearray(path.read_bytes())
    footer_at = len(data) - 8 - 29
    summary_start = int.from_bytes(data[footer_at + 9 : footer_at + 17], "little")
    data[summary_start + 20] ^= 0x01  # inside the repeated Schema record of the summary
    path.write_bytes(bytes(data))
    with McapReader(path) as r:
        assert (
            not r.indexed and r.summary_note is not None and r.summary_note.startswith("summary CRC mismatch")
        )
        assert [decode(m).data for m in r.messages()] == blobs  # the data section is intact
    code, out, err = run_info(capsys, str(path))
    assert code == 2 and "/radar" in out
    assert err.startswith(
        f"unloc info: error: {path}: summary CRC mismatch (Footer at byte {footer_at} stores "
    )


def test_two_writers_of_one_file_never_share_its_partial(tmp_path: Path) -> None:
    """The second writer is refused (one line naming the .partial) and the first one's file is intact;
    --force of a command (refuse_existing) clears a killed writer's .partial for the next one."""
    from unloc_stream.mcap.writer import refuse_existing

    out = tmp_path / "x.mcap"
    with McapWriter(out) as first:
        first.write_raw("/a", "s", "json", "jsonschema", b"{}", b"{}", 1, 1, 0)
        with pytest.raises(UnlocError, match=r"x\.mcap\.partial: exists: another writer of x\.mcap"):
            McapWriter(out)
    with McapReader(out) as reader:
        assert [m.data for m in reader.messages()] == [b"{}"]
    stale = tmp_path / "y.mcap.partial"
    stale.write_bytes(b"left by a killed writer")
    with pytest.raises(UnlocError, match="exists: another writer"):
        McapWriter(tmp_path / "y.mcap")
    assert stale.read_bytes() == b"left by a killed writer"
    refuse_existing(tmp_path / "y.mcap", force=True)
    assert not stale.exists()
    McapWriter(tmp_path / "y.mcap").close()
