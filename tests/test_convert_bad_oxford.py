"""Bad Oxford input: one line naming the file and place, exit 2, no .mcap left; or skipped with --skip-bad."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tools.fixtures.mcap_dump import read_all  # noqa: E402
from tools.fixtures.oxford import (  # noqa: E402
    radar_encoder_values,
    write_radar_png,
    write_velodyne_bin,
    write_velodyne_png,
)
from tools.fixtures.oxford_sequence import write_oxford_sequence  # noqa: E402
from unloc_stream.cli.main import main  # noqa: E402


@pytest.fixture(scope="module")
def template(tmp_path_factory):
    """A small sequence (radar, one LiDAR, one camera, INS) copied fresh for each test."""
    root = tmp_path_factory.mktemp("bad") / "seq"
    info = write_oxford_sequence(
        root,
        duration_s=0.6,
        sensors=("radar", "velodyne_left", "mono_left"),
        with_vo=False,
        with_radar_odometry=False,
        with_gps=False,
    )
    return info


@pytest.fixture
def seq(template, tmp_path):
    dst = tmp_path / "seq"
    shutil.copytree(template.root, dst)
    return dst, template.timestamps


def _fail(capsys, src: Path, *extra: str) -> str:
    out = src.parent / "out.mcap"
    rc = main(["convert", "oxford", str(src), "-o", str(out), "--jobs", "0", "--quiet", *extra])
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert not out.exists() and not out.with_name("out.mcap.partial").exists()
    assert len(err.splitlines()) == 1, err
    return err


def test_sensors_named_but_absent(seq, capsys):
    root, _ = seq
    err = _fail(capsys, root, "--sensors", "radar,stereo")
    assert err.endswith("--sensors names stereo_left, stereo_centre, stereo_right, but the folder holds no "
                        "frames of them (its sensor folders: radar, velodyne_left, mono_left)")
    err = _fail(capsys, root, "--sensors", "ins")
    assert "--sensors ins: names no camera, LiDAR or radar" in err
    err = _fail(capsys, root, "--radar-cartesian", "--cart-width", "0")
    assert "--cart-width 0: must be at least 2 pixels" in err
    err = _fail(capsys, root, "--radar-cartesian", "--cart-resolution", "-1")
    assert "--cart-resolution -1.0: must be > 0 m per pixel" in err


def test_truncated_png(seq, capsys):
    root, stamps = seq
    p = root / "radar" / f"{stamps['radar'][1]}.png"
    p.write_bytes(p.read_bytes()[:5000])
    err = _fail(capsys, root)
    assert str(p) in err and "truncated PNG" in err


def test_not_a_png(seq, capsys):
    root, stamps = seq
    p = root / "mono_left" / f"{stamps['mono_left'][2]}.png"
    p.write_bytes(b"GIF89a not an image at all")
    err = _fail(capsys, root)
    assert str(p) in err and "byte 0: not a PNG" in err


def test_radar_wrong_shape(seq, capsys):
    root, stamps = seq
    p = root / "radar" / f"{stamps['radar'][0]}.png"
    t = stamps["radar"][0] + np.arange(399) * 600
    import tools.fixtures.oxford as ox

    img = ox.radar_png_array(t, radar_encoder_values(399), np.zeros((399, 3768), np.uint8))
    ox._write_png(p, img)
    err = _fail(capsys, root)
    assert str(p) in err and "399 × 3779, expected 400 × 3779" in err


def test_radar_encoder_not_monotonic(seq, capsys):
    root, stamps = seq
    ts = stamps["radar"][1]
    p = root / "radar" / f"{ts}.png"
    enc = radar_encoder_values()
    enc[57] = enc[55]
    write_radar_png(p, ts + np.arange(400) * 625, enc, np.zeros((400, 3768), np.uint8))
    err = _fail(capsys, root)
    assert str(p) in err and "row 57: encoder" in err and "does not increase" in err


@pytest.mark.parametrize(
    "rows, cols, what",
    [(105, 96, "height 105, expected 106"), (106, 90, "width 90 is not a positive multiple of 12")],
)
def test_velodyne_png_bad_size(seq, capsys, rows, cols, what):
    root, stamps = seq
    p = root / "velodyne_left" / f"{stamps['velodyne_left'][3]}.png"
    import tools.fixtures.oxford as ox

    ox._write_png(p, np.zeros((rows, cols), np.uint8))
    err = _fail(capsys, root)
    assert str(p) in err and what in err


def test_velodyne_bin_size(seq, capsys):
    root, stamps = seq
    for ts in stamps["velodyne_left"]:
        (root / "velodyne_left" / f"{ts}.png").unlink()
        write_velodyne_bin(root / "velodyne_left" / f"{ts}.bin", np.ones((4, 10), np.float32))
    p = root / "velodyne_left" / f"{stamps['velodyne_left'][4]}.bin"
    p.write_bytes(p.read_bytes() + b"\0\0\0")
    err = _fail(capsys, root)
    assert str(p) in err and "byte 163: size is not a multiple of 16" in err


def test_ins_header(seq, capsys):
    root, _ = seq
    p = root / "gps" / "ins.csv"
    lines = p.read_text().splitlines()
    lines[0] = lines[0].replace("northing", "north")
    p.write_text("\n".join(lines) + "\n")
    err = _fail(capsys, root)
    assert str(p) in err and "line 1: header" in err


def test_ins_malformed_row(seq, capsys):
    root, _ = seq
    p = root / "gps" / "ins.csv"
    lines = p.read_text().splitlines()
    f = lines[7].split(",")
    f[5] = "12x.5"
    lines[7] = ",".join(f)
    p.write_text("\n".join(lines) + "\n")
    err = _fail(capsys, root)
    assert str(p) in err and "line 8: malformed row" in err


def test_ins_short_row(seq, capsys):
    root, _ = seq
    p = root / "gps" / "ins.csv"
    lines = p.read_text().splitlines()
    lines[4] = ",".join(lines[4].split(",")[:12])
    p.write_text("\n".join(lines) + "\n")
    err = _fail(capsys, root)
    assert "line 5: 12 columns, expected 15" in err


TABLES = {"gps/ins.csv": "/gps/ins", "gps/gps.csv": "/gps/gps", "vo/vo.csv": "/vo",
          "gt/radar_odometry.csv": "/radar_odometry"}


@pytest.fixture(scope="module")
def tables_template(tmp_path_factory):
    """A radar and stereo sequence with every pose table, and the times of each table's messages."""
    root = tmp_path_factory.mktemp("tables") / "seq"
    write_oxford_sequence(root, duration_s=3.0, sensors=("radar", "stereo"), image_size=(16, 16))
    out = root.parent / "clean.mcap"
    assert main(["convert", "oxford", str(root), "-o", str(out), "--jobs", "0", "--quiet"]) == 0
    msgs = read_all(out)
    return root, {table: [m.log_time for m in msgs[topic]] for table, topic in TABLES.items()}


def _copied_table(tables_template, tmp_path: Path, table: str) -> tuple[Path, Path, list[str], int]:
    """A copy of the template sequence: its root, the table's path and lines, and the index of a row in
    the middle of the converted window (so that its message is in the clean file)."""
    template, clean = tables_template
    root = tmp_path / "seq"
    shutil.copytree(template, root)
    p = root / table
    lines = p.read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if i > 1 and int(line.split(",")[0]) * 1000 == clean[table][2])
    return root, p, lines, k


def _convert_skipping(capsys, root: Path, tmp_path: Path, table: str, clean: dict[str, list[int]],
                      gone: int) -> str:
    """Convert with --skip-bad: the table's messages must be the clean file's but the one at `gone`;
    the stderr."""
    out = tmp_path / "skip.mcap"
    assert main(["convert", "oxford", str(root), "-o", str(out), "--jobs", "0", "--skip-bad"]) == 0
    err = capsys.readouterr().err
    assert [m.log_time for m in read_all(out)[TABLES[table]]] == [t for t in clean[table] if t != gone]
    return err


@pytest.mark.parametrize("table", TABLES)
@pytest.mark.parametrize("damage", ["malformed", "backwards", "short"])
def test_pose_table_bad_row(tables_template, tmp_path, capsys, table, damage):
    clean = tables_template[1]
    root, p, lines, k = _copied_table(tables_template, tmp_path, table)
    if damage == "malformed":
        f = lines[k].split(",")
        f[3] = "1.5e"
        lines[k] = ",".join(f)
        expected, rejected = f"line {k + 1}: malformed row", k
    elif damage == "short":  # a row cut short, as the last line of an interrupted download
        ncols = len(lines[k].split(","))
        lines[k] = ",".join(lines[k].split(",")[:3])
        expected, rejected = f"line {k + 1}: 3 columns, expected {ncols}", k
    else:
        lines[k - 1], lines[k] = lines[k], lines[k - 1]
        expected, rejected = f"line {k + 1}: ", k
    p.write_text("\n".join(lines) + "\n")
    err = _fail(capsys, root)
    assert str(p) in err and expected in err
    if damage == "backwards":
        assert "goes backwards (previous row has " in err

    err = _convert_skipping(capsys, root, tmp_path, table, clean, int(lines[rejected].split(",")[0]) * 1000)
    assert "skipped 1 bad input(s)" in err and f"{p}: {expected}" in err


TIMES_OUT = "outside the times a conversion can write (0..2^63-1 ns)"


@pytest.mark.parametrize("table, column, value, message", [
    ("gps/ins.csv", "northing", "nan", "northing 'nan' is not a finite number"),
    ("gps/ins.csv", "yaw", "1e300", "yaw '1e300' is outside -1e9..1e9"),
    ("gps/ins.csv", "latitude", "-inf", "latitude '-inf' is not a finite number"),
    # beyond 2^63-1 ns, but not beyond int64 µs: the rows after it must not be called backwards
    ("gps/ins.csv", "timestamp", "9300000000000000", "timestamp 9300000000000000 µs is " + TIMES_OUT),
    ("gps/gps.csv", "latitude", "91.5", "latitude '91.5' is outside -90..90 degrees"),
    ("gps/gps.csv", "altitude_sigma", "inf", "altitude_sigma 'inf' is not a finite number"),
    ("gps/gps.csv", "longitude_sigma", "-0.5", "longitude_sigma '-0.5' is outside 0..1e9 m"),
    ("vo/vo.csv", "roll", "NaN", "roll 'NaN' is not a finite number"),
    ("vo/vo.csv", "destination_timestamp", "-5", "destination_timestamp -5 µs is " + TIMES_OUT),
    ("gt/radar_odometry.csv", "x", "-2e9", "x '-2e9' is outside -1e9..1e9"),
    # beyond int64 itself (numpy cannot hold it)
    ("gt/radar_odometry.csv", "destination_radar_timestamp", "99999999999999999999",
     "destination_radar_timestamp 99999999999999999999 µs is " + TIMES_OUT),
])
def test_pose_table_numbers_out_of_range(tables_template, tmp_path, capsys, table, column, value, message):
    """A non-finite or absurd number, or a time outside 0..2^63-1 ns, in any column of a pose table that
    the conversion reads: one line naming the file, line and column; with --skip-bad that row alone is
    left out."""
    clean = tables_template[1]
    root, p, lines, k = _copied_table(tables_template, tmp_path, table)
    gone = int(lines[k].split(",")[0]) * 1000
    f = lines[k].split(",")
    f[lines[0].split(",").index(column)] = value
    lines[k] = ",".join(f)
    p.write_text("\n".join(lines) + "\n")
    err = _fail(capsys, root)
    assert err == f"unloc convert: error: {p}: line {k + 1}: {message}"

    err = _convert_skipping(capsys, root, tmp_path, table, clean, gone)
    assert "skipped 1 bad input(s):" in err and f"  {p}: line {k + 1}: {message}\n" in err


def test_pose_table_names_its_first_bad_line(tables_template, tmp_path, capsys):
    """The checks of the numbers run on the whole table at once, yet the line named is the first bad one,
    whatever its fault; --skip-bad lists them all in line order."""
    template, _ = tables_template
    root = tmp_path / "seq"
    shutil.copytree(template, root)
    p = root / "gps" / "ins.csv"
    lines = p.read_text().splitlines()
    f = lines[5].split(",")
    f[5] = "inf"  # northing
    lines[5] = ",".join(f)
    lines[3] = ",".join(lines[3].split(",")[:4])  # cut short, before it
    lines[9] = lines[9].replace("INS_SOLUTION_GOOD,", "INS_SOLUTION_GOOD,x")  # malformed, after it
    p.write_text("\n".join(lines) + "\n")
    assert _fail(capsys, root).endswith(f"{p}: line 4: 4 columns, expected 15")
    lines[3] = template.joinpath("gps", "ins.csv").read_text().splitlines()[3]
    p.write_text("\n".join(lines) + "\n")
    assert _fail(capsys, root) == f"unloc convert: error: {p}: line 6: northing 'inf' is not a finite number"
    out = tmp_path / "skip.mcap"
    assert main(["convert", "oxford", str(root), "-o", str(out), "--jobs", "0", "--skip-bad"]) == 0
    listed = [ln.strip() for ln in capsys.readouterr().err.splitlines() if ln.startswith(f"  {p}")]
    assert len(listed) == 2 and listed[0] == f"{p}: line 6: northing 'inf' is not a finite number"
    assert listed[1].startswith(f"{p}: line 10: malformed row (could not convert string to float: 'x")


def test_timestamps_line_names_missing_file(seq, capsys):
    root, stamps = seq
    (root / "mono_left" / f"{stamps['mono_left'][1]}.png").unlink()
    err = _fail(capsys, root)
    assert str(root / "mono_left.timestamps") in err and f"timestamp {stamps['mono_left'][1]}" in err
    assert "missing file" in err


def test_timestamps_backwards(seq, capsys):
    root, _stamps = seq
    p = root / "velodyne_left.timestamps"
    lines = p.read_text().splitlines()
    lines[2], lines[3] = lines[3], lines[2]
    p.write_text("\n".join(lines) + "\n")
    err = _fail(capsys, root)
    assert str(p) in err and "line 4" in err and "goes backwards" in err


def test_empty_and_unknown_folders(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    err = _fail(capsys, empty)
    assert str(empty) in err and "it is empty" in err and "expected an Oxford RobotCar sequence folder" in err
    other = tmp_path / "other"
    (other / "pictures").mkdir(parents=True)
    err = _fail(capsys, other)
    assert "it holds pictures" in err and "radar/" in err
    err = _fail(capsys, tmp_path / "nope")
    assert "not a folder" in err


def test_skip_bad_counts_and_continues(seq, capsys, tmp_path):
    root, stamps = seq
    bad_radar = root / "radar" / f"{stamps['radar'][1]}.png"
    bad_radar.write_bytes(bad_radar.read_bytes()[:4000])
    bad_lidar = root / "velodyne_left" / f"{stamps['velodyne_left'][2]}.png"
    write_velodyne_png(bad_lidar, np.ones((32, 24)), np.ones((32, 24)), np.zeros(24), np.zeros(24))
    import tools.fixtures.oxford as ox

    ox._write_png(bad_lidar, np.zeros((100, 24), np.uint8))
    (root / "mono_left" / f"{stamps['mono_left'][0]}.png").unlink()
    out = tmp_path / "skip.mcap"
    assert main(["convert", "oxford", str(root), "-o", str(out), "--jobs", "0", "--skip-bad"]) == 0
    err = capsys.readouterr().err
    assert "skipped 3 bad input(s)" in err and str(bad_radar) in err and str(bad_lidar) in err
    msgs = read_all(out)
    assert len(msgs["/radar"]) == len(stamps["radar"]) - 1
    assert len(msgs["/velodyne_left"]) == len(stamps["velodyne_left"]) - 1
    assert len(msgs["/mono_left"]) == len(stamps["mono_left"]) - 1
    lidar_times = {m.log_time for m in msgs["/velodyne_left"]}
    # Groups never name a skipped frame, and a skipped anchor has no group.
    for m in msgs["/unloc/samples"]:
        ref = m.value["frames"].get("velodyne_left")
        assert ref is None or ref["timestamp_ns"] in lidar_times
        assert m.value["timestamp_ns"] != stamps["radar"][1] * 1000
    assert len(msgs["/unloc/samples"]) == len(stamps["radar"]) - 1
    assert [m.value["index"] for m in msgs["/unloc/samples"]] == list(range(len(stamps["radar"]) - 1))


def test_ins_not_text(seq, capsys):
    root, _ = seq
    p = root / "gps" / "ins.csv"
    lines = p.read_bytes().split(b"\n")
    lines[2] = lines[2][:10] + b"\xff\xfe" + lines[2][10:]
    p.write_bytes(b"\n".join(lines))
    err = _fail(capsys, root)
    assert str(p) in err and "line 3, byte" in err and "not text" in err
