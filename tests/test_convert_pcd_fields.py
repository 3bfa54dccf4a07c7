"""`unloc convert pcd`: header corners of PCD v0.7 (padding, COUNT, 64-bit ints, one point, VIEWPOINT)
and the order of integer-named scans; every file is written byte by byte here, not by pypcd4."""

from __future__ import annotations

import struct
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tools.fixtures.mcap_dump import cloud_points, read_all  # noqa: E402
from unloc_stream.cli.main import main  # noqa: E402
from unloc_stream.datasets.pcd import read_pcd  # noqa: E402
from unloc_stream.errors import UnlocError  # noqa: E402

X = np.array([1.5, -2.25, np.nan], "<f4")
Y = np.array([10.0, 20.5, -30.0], "<f4")


def _header(fields: str, size: str, typ: str, count: str | None, n: int, data: str,
            viewpoint: str | None = "0 0 0 1 0 0 0") -> bytes:
    lines = ["# .PCD v0.7 - Point Cloud Data file format", "VERSION 0.7", f"FIELDS {fields}", f"SIZE {size}",
             f"TYPE {typ}"]
    lines += [f"COUNT {count}"] if count is not None else []
    lines += [f"WIDTH {n}", "HEIGHT 1"]
    lines += [f"VIEWPOINT {viewpoint}"] if viewpoint is not None else []
    lines += [f"POINTS {n}", f"DATA {data}"]
    return ("\n".join(lines) + "\n").encode()


def _literal_lzf(raw: bytes) -> bytes:
    """An LZF stream of literal runs only (valid LZF, no compression): any size of block compresses."""
    out = bytearray()
    for k in range(0, len(raw), 32):
        run = raw[k : k + 32]
        out.append(len(run) - 1)
        out += run
    return bytes(out)


def _compressed(header: bytes, columns: list[bytes]) -> bytes:
    raw = b"".join(columns)
    block = _literal_lzf(raw)
    return header + struct.pack("<II", len(block), len(raw)) + block


def _xy(points: np.ndarray) -> tuple[list[str], np.ndarray, np.ndarray]:
    return list(points.dtype.names), points["x"], points["y"]


def _same(a: np.ndarray, b: np.ndarray) -> None:
    assert a.dtype == b.dtype and a.tobytes() == b.tobytes()  # bit for bit, NaN included


def _convert(*args: str) -> int:
    return main(["convert", *args, "--quiet"])


def _tum(path: Path, n: int) -> list[float]:
    """n TUM rows 0.1 s apart with x = 10 · row, so a frame's pose names its row."""
    path.write_text("".join(f"{100 + 0.1 * k:.1f} {10.0 * k} 0 0 0 0 0 1\n" for k in range(n)))
    return [10.0 * k for k in range(n)]


def _xyz_scan(path: Path, x: float, viewpoint: str = "0 0 0 1 0 0 0") -> None:
    pts = np.array([[x, 1.0, 2.0], [x, 3.0, 4.0]], "<f4")
    path.write_bytes(_header("x y z", "4 4 4", "F F F", "1 1 1", 2, "binary", viewpoint) + pts.tobytes())


# --- padding -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("data", ["binary", "binary_compressed", "ascii"])
def test_padding_fields_are_left_out_by_position(tmp_path, data):
    """`_` fields (COUNT 1, two of them, or PCL's `_ SIZE 1 TYPE U COUNT 4`) are skipped, not decoded."""
    pad4 = np.full(4 * 3, 0xAA, "u1").reshape(3, 4)
    cases = {
        "one": ("x _ y", "4 4 4", "F F F", "1 1 1", [X, np.full(3, -999, "<f4"), Y]),
        "two": ("x _ y _", "4 4 4 4", "F F F F", "1 1 1 1", [X, np.zeros(3, "<f4"), Y, np.ones(3, "<f4")]),
        "pcl": ("x _ y", "4 1 4", "F U F", "1 4 1", [X, pad4, Y]),
    }
    for name, (fields, size, typ, count, cols) in cases.items():
        head = _header(fields, size, typ, count, 3, data)
        if data == "binary":
            rows = b"".join(b"".join(c[k].tobytes() for c in cols) for k in range(3))
            body = head + rows
        elif data == "binary_compressed":
            body = _compressed(head, [c.tobytes() for c in cols])
        else:
            text = "".join(" ".join(" ".join(str(v) for v in np.atleast_1d(c[k])) for c in cols) + "\n"
                           for k in range(3))
            body = head + text.encode()
        path = tmp_path / f"{name}_{data}.pcd"
        path.write_bytes(body)
        names, x, y = _xy(read_pcd(body, str(path)))
        assert names == ["x", "y"], name
        _same(x, X)
        _same(y, Y)


def test_padding_scans_convert_even_with_skip_bad(tmp_path):
    """A folder of padded scans converts with every scan kept and only the real fields in the message."""
    folder = tmp_path / "scans"
    folder.mkdir()
    for k in range(2):
        rows = b"".join(struct.pack("<f", X[i] + k) + b"\xaa" * 4 + struct.pack("<f", Y[i]) for i in range(3))
        (folder / f"{k}.pcd").write_bytes(_header("x _ y", "4 1 4", "F U F", "1 4 1", 3, "binary") + rows)
    _tum(tmp_path / "p.tum", 2)
    out = tmp_path / "o.mcap"
    assert _convert("pcd", str(folder), "--poses", str(tmp_path / "p.tum"), "-o", str(out), "--jobs", "0",
                    "--skip-bad") == 0
    clouds = read_all(out)["/lidar"]
    assert len(clouds) == 2
    for k, m in enumerate(clouds):
        assert [f.name for f in m.value.fields] == ["x", "y"] and m.value.point_stride == 8
        pts = cloud_points(m.value)
        _same(pts["x"], (X + np.float32(k)).astype("<f4"))
        _same(pts["y"], Y)


# --- decode failures ------------------------------------------------------------------------------


def test_a_decoder_failure_is_one_line_naming_the_file(tmp_path, monkeypatch, capsys):
    """Whatever pypcd4 raises on a file's data becomes one UnlocError line naming the file; --skip-bad
    skips that scan and keeps the rest."""
    from pypcd4 import PointCloud

    folder = tmp_path / "scans"
    folder.mkdir()
    for k in range(3):
        _xyz_scan(folder / f"{k}.pcd", float(k))
    _tum(tmp_path / "p.tum", 3)
    real = PointCloud.from_fileobj
    calls = {"n": 0}

    def flaky(fp):
        calls["n"] += 1
        if calls["n"] == 2:
            raise TypeError("first line of a long error\nsecond line\n  third line")
        return real(fp)

    monkeypatch.setattr(PointCloud, "from_fileobj", staticmethod(flaky))
    bad = folder / "1.pcd"
    calls["n"] = 1  # the next call is the second: it raises
    with pytest.raises(UnlocError) as info:
        read_pcd(bad.read_bytes(), str(bad))
    assert str(info.value) == f"{bad}: PCD data does not decode: TypeError: first line of a long error"
    calls["n"] = 0
    out = tmp_path / "o.mcap"
    args = ["pcd", str(folder), "--poses", str(tmp_path / "p.tum"), "-o", str(out), "--jobs", "0"]
    assert main(["convert", *args, "--quiet"]) == 2
    assert capsys.readouterr().err.splitlines() == [f"unloc convert: error: {info.value}"]
    assert not out.exists()
    calls["n"] = 0
    assert main(["convert", *args, "--skip-bad"]) == 0
    assert "skipped 1 bad input(s)" in capsys.readouterr().err
    assert [cloud_points(m.value)["x"][0] for m in read_all(out)["/lidar"]] == [0.0, 2.0]


def test_one_point_ascii_and_a_header_without_count(tmp_path):
    """An ascii PCD of one point gives one point; COUNT may be left out (1 per field, PCD v0.7)."""
    path = tmp_path / "one.pcd"
    body = _header("x y z", "4 4 4", "F F F", "1 1 1", 1, "ascii") + b"1.5 -2.25 3\n"
    pts = read_pcd(body, str(path))
    assert pts.shape == (1,) and pts.tolist() == [(1.5, -2.25, 3.0)]
    for data in ("ascii", "binary", "binary_compressed"):
        head = _header("x y i", "4 4 1", "F F U", None, 3, data, viewpoint=None)
        ints = np.array([7, 200, 255], "u1")
        if data == "ascii":
            body = head + "".join(f"{X[k]} {Y[k]} {ints[k]}\n" for k in range(3)).encode()
        elif data == "binary":
            body = head + b"".join(X[k].tobytes() + Y[k].tobytes() + ints[k].tobytes() for k in range(3))
        else:
            body = _compressed(head, [X.tobytes(), Y.tobytes(), ints.tobytes()])
        pts = read_pcd(body, str(tmp_path / f"nocount_{data}.pcd"))
        assert list(pts.dtype.names) == ["x", "y", "i"], data
        _same(pts["x"], X)
        _same(pts["y"], Y)
        _same(pts["i"], ints)


def test_header_faults_are_one_line_with_the_place(tmp_path):
    """Faults pypcd4 would report in several lines (or not at all) are refused by the header check."""
    path = tmp_path / "bad.pcd"
    good = _header("x y z", "4 4 4", "F F F", "1 1 1", 1, "binary")
    for old, new, message in (
        (b"VERSION 0.7", b"VERSION 0.6", "PCD VERSION 0.6 is not supported (0.7 is)"),
        (b"COUNT 1 1 1", b"COUNT 1 0 1", "PCD COUNT '0' of field 'y' is not a positive integer"),
        (b"COUNT 1 1 1", b"COUNT 1 1 3", "PCD field 'z' has COUNT 3; only padding (_) may have COUNT > 1"),
        (b"FIELDS x y z", b"FIELDS x y x", "PCD FIELDS names 'x' twice"),
        (b"FIELDS x y z", b"FIELDS _ _ _", "PCD FIELDS names no field but padding (_)"),
        (b"VIEWPOINT 0 0 0 1 0 0 0", b"VIEWPOINT 0 0 0 1 0",
         "PCD VIEWPOINT needs 7 numbers (tx ty tz qw qx qy qz), got '0 0 0 1 0'"),
    ):
        body = good.replace(old, new) + b"\x00" * 36
        with pytest.raises(UnlocError) as info:
            read_pcd(body, str(path))
        assert str(info.value) == f"{path}: byte {body.index(new)}: {message}"


# --- types ----------------------------------------------------------------------------------------


def test_64_bit_integer_fields(tmp_path):
    """TYPE I/U SIZE 8 are read exactly; a PointCloud has no 64-bit integers, so the message holds them
    as float64 where every value is exact, and a value float64 cannot hold is refused with its place."""
    s = np.array([-(2**40), 5, 2**62], "<i8")
    u = np.array([2**63, 1, 2**53], "<u8")
    head = _header("x s u", "4 8 8", "F I U", "1 1 1", 3, "binary")
    body = head + b"".join(X[k].tobytes() + s[k].tobytes() + u[k].tobytes() for k in range(3))
    pts = read_pcd(body, str(tmp_path / "a.pcd"))
    _same(pts["s"], s)
    _same(pts["u"], u)
    folder = tmp_path / "scans"
    folder.mkdir()
    (folder / "0.pcd").write_bytes(body)
    (folder / "1.pcd").write_bytes(body)
    _tum(tmp_path / "p.tum", 2)
    out = tmp_path / "o.mcap"
    assert _convert("pcd", str(folder), "--poses", str(tmp_path / "p.tum"), "-o", str(out), "--jobs", "0") \
        == 0
    m = read_all(out)["/lidar"][0]
    assert [(f.name, f.type) for f in m.value.fields] == [("x", 7), ("s", 8), ("u", 8)]
    got = cloud_points(m.value)
    assert got["s"].tolist() == [-(2.0**40), 5.0, 2.0**62] and got["u"].tolist() == [2.0**63, 1.0, 2.0**53]
    _same(got["x"], X)


def test_a_lossy_64_bit_value_names_the_file_field_and_point(tmp_path, capsys):
    u = np.array([1, 2**53 + 1], "<u8")
    folder = tmp_path / "scans"
    folder.mkdir()
    head = _header("x u", "4 8", "F U", "1 1", 2, "binary")
    for k in range(2):
        (folder / f"{k}.pcd").write_bytes(head + b"".join(X[i].tobytes() + u[i].tobytes() for i in range(2)))
    _tum(tmp_path / "p.tum", 2)
    out = tmp_path / "o.mcap"
    assert _convert("pcd", str(folder), "--poses", str(tmp_path / "p.tum"), "-o", str(out), "--jobs", "0") \
        == 2
    assert capsys.readouterr().err.splitlines() == [
        f"unloc convert: error: {folder / '0.pcd'}: point 1: PCD field 'u' (U 8) holds 9007199254740993, "
        "which float64 cannot hold exactly (a PointCloud has no 64-bit integers)"]
    assert not out.exists()


# --- order and viewpoint --------------------------------------------------------------------------


def test_integer_scan_names_pair_in_numeric_order(tmp_path):
    """1.pcd, 2.pcd, 10.pcd (Apollo ids are not zero-padded) pair with rows 1, 2, 3, not 1, 10, 2."""
    folder = tmp_path / "scans"
    folder.mkdir()
    for k in (10, 2, 1):
        _xyz_scan(folder / f"{k}.pcd", float(k))
    rows = _tum(tmp_path / "p.tum", 3)
    out = tmp_path / "o.mcap"
    assert _convert("pcd", str(folder), "--poses", str(tmp_path / "p.tum"), "-o", str(out), "--jobs", "0") \
        == 0
    msgs = read_all(out)
    assert [float(cloud_points(m.value)["x"][0]) for m in msgs["/lidar"]] == [1.0, 2.0, 10.0]
    assert [m.value.pose.position.x for m in msgs["/ground_truth/lidar"]] == rows
    # Names that are not all integers keep the text order: a10 before a2.
    other = tmp_path / "named"
    other.mkdir()
    for k, name in enumerate(("a2", "a10", "b1")):
        _xyz_scan(other / f"{name}.pcd", float(k))
    assert _convert("pcd", str(other), "--poses", str(tmp_path / "p.tum"), "-o", str(tmp_path / "n.mcap"),
                    "--jobs", "0") == 0
    got = [float(cloud_points(m.value)["x"][0]) for m in read_all(tmp_path / "n.mcap")["/lidar"]]
    assert got == [1.0, 0.0, 2.0]


@pytest.mark.parametrize("jobs", ["0", "2"])
def test_a_viewpoint_is_not_applied_and_warned_once(tmp_path, capfd, jobs):
    """PCL keeps points in the frame they are stored in; a non-default VIEWPOINT gives one warning for
    the conversion (whatever the number of decoder processes) and the points stay as stored."""
    folder = tmp_path / "scans"
    folder.mkdir()
    for k in range(4):
        _xyz_scan(folder / f"{k}.pcd", float(k), viewpoint="1 2 3 0.7071068 0 0 0.7071068")
    _tum(tmp_path / "p.tum", 4)
    out = tmp_path / "o.mcap"
    assert _convert("pcd", str(folder), "--poses", str(tmp_path / "p.tum"), "-o", str(out), "--jobs", jobs) \
        == 0
    err = capfd.readouterr().err.strip().splitlines()
    assert err == [f"unloc convert: warning: {folder / '0.pcd'}: VIEWPOINT 1 2 3 0.7071068 0 0 0.7071068 is "
                   "not applied: the points are kept as stored (as PCL does; the viewpoint is only the "
                   "acquisition origin)"]
    for k, m in enumerate(read_all(out)["/lidar"]):
        pts = cloud_points(m.value)
        assert pts.tolist() == [(float(k), 1.0, 2.0), (float(k), 3.0, 4.0)]
        p, q = m.value.pose.position, m.value.pose.orientation
        assert (p.x, p.y, p.z, q.x, q.y, q.z, q.w) == (0, 0, 0, 0, 0, 0, 1)


def test_the_decoder_reports_a_viewpoint_to_the_writer_and_prints_nothing(tmp_path, capfd):
    """A decoder process cannot know whether another has warned, so each result carries the finding and
    the writer warns; decoding prints nothing, however often (no per-process flag)."""
    from unloc_stream.datasets.base import SourceFrame
    from unloc_stream.datasets.pcd import VIEWPOINT_WARNING, decode_pcd

    scan = tmp_path / "a.pcd"
    _xyz_scan(scan, 1.0, viewpoint="1 2 3 1 0 0 0")
    frame = SourceFrame("lidar", "/lidar", 1, str(scan), "", "lidar")
    text = (f"{scan}: VIEWPOINT 1 2 3 1 0 0 0 is not applied: the points are kept as stored (as PCL does; "
            "the viewpoint is only the acquisition origin)")
    for _ in range(2):
        assert decode_pcd(frame).warnings == [(VIEWPOINT_WARNING, text)]
    warned = SourceFrame("lidar", "/lidar", 1, str(scan), "", "lidar", (("viewpoint_warned", True),))
    assert decode_pcd(warned).warnings == []
    assert capfd.readouterr().err == ""


def test_a_later_viewpoint_is_warned_once_with_decoder_processes(tmp_path, capfd):
    """The first scan has no VIEWPOINT (so the listing does not warn), the later ones have: with two decoder
    processes, which both decode some of them (the first task of 8 scans holds a large ASCII scan, so the
    other process takes the next), the conversion warns once, naming the first scan that has one."""
    folder = tmp_path / "scans"
    folder.mkdir()
    n = 100_000
    pts = np.random.default_rng(0).random((n, 3)).astype("<f4")
    body = "".join(f"{a} {b} {c}\n" for a, b, c in pts.tolist()).encode()
    (folder / "00.pcd").write_bytes(_header("x y z", "4 4 4", "F F F", "1 1 1", n, "ascii") + body)
    for k in range(1, 24):
        _xyz_scan(folder / f"{k:02d}.pcd", float(k), viewpoint=f"{k} 0 0 1 0 0 0")
    _tum(tmp_path / "p.tum", 24)
    out = tmp_path / "o.mcap"
    assert _convert("pcd", str(folder), "--poses", str(tmp_path / "p.tum"), "-o", str(out), "--jobs", "2") \
        == 0
    err = capfd.readouterr().err.strip().splitlines()
    assert err == [f"unloc convert: warning: {folder / '01.pcd'}: VIEWPOINT 1 0 0 1 0 0 0 is not applied: "
                   "the points are kept as stored (as PCL does; the viewpoint is only the acquisition "
                   "origin)"]
    assert len(read_all(out)["/lidar"]) == 24


def test_a_later_viewpoint_is_warned_once_and_a_default_one_not_at_all(tmp_path, capsys):
    folder = tmp_path / "scans"
    folder.mkdir()
    for k in range(3):
        _xyz_scan(folder / f"{k}.pcd", float(k), viewpoint="0 0 0 1 0 0 0" if k == 0 else f"{k} 0 0 1 0 0 0")
    _tum(tmp_path / "p.tum", 3)
    args = ["pcd", str(folder), "--poses", str(tmp_path / "p.tum"), "--jobs", "0"]
    for run in range(2):  # a second conversion in the same process warns again
        assert _convert(*args, "-o", str(tmp_path / f"o{run}.mcap")) == 0
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"unloc convert: warning: {folder / '1.pcd'}: VIEWPOINT 1 0 0 1 0 0 0 is not applied: "
                       "the points are kept as stored (as PCL does; the viewpoint is only the acquisition "
                       "origin)"]
    for k in range(3):
        _xyz_scan(folder / f"{k}.pcd", float(k), viewpoint="0 0 0 -1 0 0 0" if k else "0 0 0 1 0 0 0")
    assert _convert(*args, "-o", str(tmp_path / "d.mcap")) == 0
    assert capsys.readouterr().err == ""
