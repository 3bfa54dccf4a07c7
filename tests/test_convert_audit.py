"""`unloc convert` after the new-user audit: output kept, pose rows, `.` as the source, number checks,
SIGTERM and Ctrl-C, the window, the output path, and the warnings of what is left out."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tools.fixtures.apollo import write_apollo_session  # noqa: E402
from tools.fixtures.kitti import write_kitti_sequence  # noqa: E402
from tools.fixtures.mcap_dump import attachments, metadata, read_all  # noqa: E402
from tools.fixtures.oxford import OXFORD_EXTRINSICS, write_camera_model, write_extrinsics  # noqa: E402
from tools.fixtures.oxford_sequence import write_oxford_sequence  # noqa: E402
from tools.fixtures.pcd import drive, scan_points, write_kitti_poses, write_pcd, write_tum  # noqa: E402
from unloc_stream.cli.main import main  # noqa: E402
from unloc_stream.datasets import spool  # noqa: E402


def _convert(*args: str) -> int:
    return main(["convert", *args, "--jobs", "0", "--quiet"])


def _fail(capsys, *args: str) -> str:
    """Run a conversion that must fail: exit 2, one line, no output nor partial file."""
    out = Path(args[args.index("-o") + 1])
    existed = out.exists()
    rc = _convert(*args)
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert out.exists() == existed and not Path(f"{out}.partial").exists()
    assert len(err.splitlines()) == 1, err
    return err


@pytest.fixture(scope="module")
def template(tmp_path_factory):
    """A 1 s Oxford sequence: radar, a Velodyne (png and bin), stereo, INS, GPS, VO, radar odometry."""
    root = tmp_path_factory.mktemp("audit") / "seq"
    return write_oxford_sequence(root, duration_s=1.0, sensors=("radar", "velodyne_left", "stereo"),
                                 velodyne_format="both", with_models=True)


@pytest.fixture
def seq(template, tmp_path):
    dst = tmp_path / "seq"
    shutil.copytree(template.root, dst)
    return dst, template.timestamps


def _times_ns(path: Path) -> np.ndarray:
    """The first column of an Oxford CSV (µs) as ns."""
    return np.array([int(r.split(",")[0]) for r in path.read_text().splitlines()[1:]], dtype=np.int64) * 1000


# --- 1, 12: every frame bad ------------------------------------------------------------------------


def test_every_frame_bad_keeps_the_existing_output_and_names_the_first_reason(tmp_path, capsys):
    info = write_kitti_sequence(tmp_path / "d", frames=3, points=20)
    out = tmp_path / "k.mcap"
    assert _convert("kitti", str(info.root), "-o", str(out)) == 0
    before = out.read_bytes()
    for scan in sorted((info.root / "velodyne").glob("*.bin")):
        scan.write_bytes(scan.read_bytes()[:-4])
    err = _fail(capsys, "kitti", str(info.root), "-o", str(out), "--skip-bad", "--force")
    first = info.root / "velodyne" / "000000.bin"
    assert err == (f"unloc convert: error: {out}: every frame was bad (3 of 3), so no file was written and "
                   f"the existing one is kept; the first: {first}: byte 316: size is not a multiple of 16 "
                   "(N × 4 float32) (and 2 more)")
    assert out.read_bytes() == before


# --- 2: pose rows ----------------------------------------------------------------------------------


def _rows_around(t: np.ndarray, lo: int, hi: int) -> list[int]:
    inside = [k for k, v in enumerate(t) if lo <= v < hi]
    return [int(t[k]) for k in sorted({*inside, inside[0] - 1, inside[-1] + 1}) if 0 <= k < len(t)]


def test_pose_rows_all_without_a_window_and_one_beyond_each_end_with_one(seq, tmp_path):
    root, stamps = seq
    tables = {"/gps/ins": root / "gps" / "ins.csv", "/gps/gps": root / "gps" / "gps.csv",
              "/vo": root / "vo" / "vo.csv", "/radar_odometry": root / "gt" / "radar_odometry.csv"}
    out = tmp_path / "all.mcap"
    assert _convert("oxford", str(root), "-o", str(out)) == 0
    msgs = read_all(out)
    t0 = min(s[0] for s in stamps.values()) * 1000
    assert _times_ns(tables["/gps/ins"])[0] < t0  # the INS starts before the first frame: kept too
    for topic, table in tables.items():
        assert [m.log_time for m in msgs[topic]] == list(_times_ns(table)), topic
    out = tmp_path / "part.mcap"
    assert _convert("oxford", str(root), "-o", str(out), "--start", "0.3", "--duration", "0.4") == 0
    msgs = read_all(out)
    lo, hi = t0 + 300_000_000, t0 + 700_000_000
    for topic, table in tables.items():
        got = [m.log_time for m in msgs[topic]]
        assert got == _rows_around(_times_ns(table), lo, hi), topic
    frames = [m.log_time for m in msgs["/velodyne_left"]]
    ins = [m.log_time for m in msgs["/gps/ins"]]
    assert frames and ins[0] <= frames[0] and ins[-1] >= frames[-1]  # every frame between two poses


# --- 3: `.` as the source --------------------------------------------------------------------------


def test_dot_as_the_source_keeps_its_name_and_the_kitti_poses(tmp_path, monkeypatch):
    info = write_kitti_sequence(tmp_path / "d", frames=3, points=20)
    monkeypatch.chdir(info.root)
    out = tmp_path / "k.mcap"
    assert _convert("kitti", ".", "-o", str(out)) == 0
    assert len(read_all(out)["/ground_truth/lidar"]) == 3  # ../../poses/00.txt found from `.`
    assert metadata(out)["dataset"]["source"] == "00"
    facts = json.loads(attachments(out)["unloc/convert.json"])
    assert facts["source"] == "00" and facts["ground_truth"] == "poses"
    ox = write_oxford_sequence(tmp_path / "seq", duration_s=0.3, sensors=("radar",), with_gps=False,
                                with_radar_odometry=False)
    monkeypatch.chdir(ox.root)
    assert _convert("oxford", ".", "-o", str(tmp_path / "o.mcap")) == 0
    assert metadata(tmp_path / "o.mcap")["dataset"]["source"] == "seq"
    folder = _pcd_scans(tmp_path / "scans", [100.0, 100.1])
    monkeypatch.chdir(folder)
    poses = ["--poses", str(folder.parent / "p.tum"), "--match", "time"]
    assert _convert("pcd", ".", "-o", str(tmp_path / "p.mcap"), *poses) == 0
    assert metadata(tmp_path / "p.mcap")["dataset"]["source"] == "scans"
    session = write_apollo_session(tmp_path / "TestData" / "Route" / "2018-10-03", frames=2).root
    monkeypatch.chdir(session)
    assert _convert("apollo", ".", "-o", str(tmp_path / "a.mcap")) == 0
    assert metadata(tmp_path / "a.mcap")["dataset"]["source"] == "2018-10-03"


def _pcd_scans(folder: Path, times: list[float], names: list[str] | None = None) -> Path:
    """Scans named by their times (or `names`) and a TUM table `p.tum` beside the folder."""
    rng = np.random.default_rng(5)
    for t, name in zip(times, names or [f"{t:.6f}" for t in times], strict=True):
        write_pcd(folder / f"{name}.pcd", scan_points(20, t, rng)[:3], ("x", "y", "z"),
                  (np.float32,) * 3, encoding="binary")
    table = [*sorted(set(times)), max(times) + 0.1]
    xyz, quat = drive(len(table), rng)
    write_tum(folder.parent / "p.tum", table, xyz, quat)
    return folder


# --- 4: numbers ------------------------------------------------------------------------------------

TIMES_OUT = "outside the times a conversion can write (0..2^63-1 ns)"


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--time-offset", "-5"], "--time-offset -5.0: puts the scan of {times} line 1 at -5000000000 ns, "
                                  + TIMES_OUT),
        (["--time-offset", "1e12"], "--time-offset 1000000000000.0: puts the scan of {times} line 1 at "
                                    "1000000000000000000000 ns, " + TIMES_OUT),
        (["--time-offset", "nan"], "--time-offset nan: must be a finite number of seconds"),
        (["--start", "inf"], "--start inf: must be a finite number of seconds, 0 or more"),
        (["--duration", "inf"], "--duration inf: must be a finite number of seconds > 0"),
        (["--max-gap", "inf"], "--max-gap inf: must be a finite number of seconds, 0 (no limit) or more"),
        (["--max-gap", "1e300"], "--max-gap 1e+300: must be a finite number of seconds, 0 (no limit) or "
                                 "more, below 2^63 ns (292 years)"),
    ],
)
def test_kitti_and_common_numbers_are_checked(tmp_path, capsys, extra, message):
    info = write_kitti_sequence(tmp_path / "d", frames=2, points=20)
    err = _fail(capsys, "kitti", str(info.root), "-o", str(tmp_path / "o.mcap"), *extra)
    assert err == "unloc convert: error: " + message.format(times=info.root / "times.txt")


@pytest.mark.parametrize("rate", ["0", "-10", "inf", "nan"])
def test_pcd_rate_is_checked(tmp_path, capsys, rate):
    folder = _pcd_scans(tmp_path / "scans", [100.0, 100.1])
    write_kitti_poses(tmp_path / "p.txt", np.tile(np.eye(4), (2, 1, 1)))
    err = _fail(capsys, "pcd", str(folder), "-o", str(tmp_path / "o.mcap"), "--poses",
                str(tmp_path / "p.txt"), "--pose-format", "kitti", "--rate", rate)
    assert err == (f"unloc convert: error: --rate {float(rate)}: must be a finite number > 0 (frames per "
                   "second)")


def test_a_pose_time_beyond_the_range_names_the_file_and_line(tmp_path, capsys):
    folder = _pcd_scans(tmp_path / "scans", [100.0, 100.1])
    (tmp_path / "p.tum").write_text("-1.0 0 0 0 0 0 0 1\n0.1 1 0 0 0 0 0 1\n")
    err = _fail(capsys, "pcd", str(folder), "-o", str(tmp_path / "o.mcap"), "--poses",
                str(tmp_path / "p.tum"))
    assert err == f"unloc convert: error: {tmp_path / 'p.tum'}: line 1: time -1000000000 ns is " + TIMES_OUT


def _damage(path: Path, line: int, column: int, value: str, sep: str = " ") -> None:
    """Put `value` in a column of a line (1-based) of a table."""
    rows = path.read_text().splitlines()
    fields = rows[line - 1].split(sep)
    fields[column] = value
    rows[line - 1] = sep.join(fields)
    path.write_text("\n".join(rows) + "\n")


@pytest.mark.parametrize("fmt, column, value, message", [
    ("tum", 1, "nan", "x 'nan' is not a finite number"),
    ("tum", 6, "1e300", "qz '1e300' is outside -1e9..1e9"),
    ("tum", 0, "inf", "bad time 'inf'"),  # these two were tracebacks (OverflowError, ValueError)
    ("tum", 0, "nan", "bad time 'nan'"),
    ("csv", 7, "-inf", "qw '-inf' is not a finite number"),
    ("kitti", 3, "nan", "tx 'nan' is not a finite number"),
    ("tum", 7, "0", "quaternion qx qy qz qw = 0 0 0 0 has zero norm (no rotation)"),  # was a ValueError
    ("csv", 7, "0.0", "quaternion qx qy qz qw = 0 0 0 0 has zero norm (no rotation)"),
    ("kitti", 0, "0", "r00 … r22 is not a rotation (determinant 0)"),  # was an error naming no line
    ("kitti", 0, "2", "r00 … r22 is not a rotation (R·Rᵀ is off the identity by 3)"),  # was taken as I
])
def test_pcd_pose_rows_are_range_checked(tmp_path, capsys, fmt, column, value, message):
    folder = _pcd_scans(tmp_path / "scans", [100.0, 100.1])
    poses = tmp_path / f"p.{fmt}"
    rows = {"tum": "100.0 0.5 0 0 0 0 0 1\n100.1 1.5 0 0 0 0 0 1\n",
            "csv": "timestamp,x,y,z,qx,qy,qz,qw\n100.0,0.5,0,0,0,0,0,1\n100.1,1.5,0,0,0,0,0,1\n",
            "kitti": "1 0 0 0.5 0 1 0 0 0 0 1 0\n1 0 0 1.5 0 1 0 0 0 0 1 0\n"}
    poses.write_text(rows[fmt])
    line = 2 if fmt == "csv" else 1
    _damage(poses, line, column, value, "," if fmt == "csv" else " ")
    err = _fail(capsys, "pcd", str(folder), "-o", str(tmp_path / "o.mcap"), "--poses", str(poses),
                "--pose-format", fmt)
    assert err == f"unloc convert: error: {poses}: line {line}: {message}"


def test_a_pose_time_out_of_range_is_that_rows_fault_and_skipped(tmp_path, capsys):
    """A time beyond 2^63-1 ns is checked per row, before the order: with --skip-bad it is that row (and,
    paired by order, its scan) that is left out, not every row after it as going backwards."""
    folder = _pcd_scans(tmp_path / "scans", [100.0, 100.1, 100.2])
    (tmp_path / "p.tum").write_text("1e400 0 0 0 0 0 0 1\n100.1 1 0 0 0 0 0 1\n100.2 2 0 0 0 0 0 1\n")
    args = ["pcd", str(folder), "-o", str(tmp_path / "o.mcap"), "--poses", str(tmp_path / "p.tum")]
    message = f"{tmp_path / 'p.tum'}: line 1: time 1.000e+409 ns is " + TIMES_OUT
    assert _fail(capsys, *args) == "unloc convert: error: " + message
    assert main(["convert", *args, "--jobs", "0", "--skip-bad"]) == 0
    err = capsys.readouterr().err
    assert f"skipped 1 bad input(s):\n  {message}\n" in err
    assert [m.value.pose.position.x for m in read_all(tmp_path / "o.mcap")["/ground_truth/lidar"]] == [1, 2]


def test_apollo_and_kitti_rows_are_range_checked(tmp_path, capsys):
    session = write_apollo_session(tmp_path / "apollo", frames=3, points=20).root
    gt = session / "poses" / "gt_poses.txt"
    _damage(gt, 2, 4, "inf")
    err = _fail(capsys, "apollo", str(session), "-o", str(tmp_path / "a.mcap"))
    assert err == f"unloc convert: error: {gt}: line 2: z 'inf' is not a finite number"
    _damage(gt, 2, 4, "0")
    for column in (5, 6, 7, 8):
        _damage(gt, 3, column, "0")
    err = _fail(capsys, "apollo", str(session), "-o", str(tmp_path / "a.mcap"))
    assert err == (f"unloc convert: error: {gt}: line 3: quaternion qx qy qz qw = 0 0 0 0 has zero norm "
                   "(no rotation)")  # was "quaternion with zero norm or non-finite values"
    info = write_kitti_sequence(tmp_path / "k", frames=3, points=20)
    _damage(info.root / "times.txt", 3, 0, "inf")  # was an OverflowError traceback
    err = _fail(capsys, "kitti", str(info.root), "-o", str(tmp_path / "k.mcap"))
    assert err == f"unloc convert: error: {info.root / 'times.txt'}: line 3: not a time 'inf'"
    _damage(info.root / "times.txt", 3, 0, "2.000000e-01")
    _damage(info.poses_path, 2, 0, "1e300")
    err = _fail(capsys, "kitti", str(info.root), "-o", str(tmp_path / "k.mcap"))
    assert err == f"unloc convert: error: {info.poses_path}: line 2: r00 '1e300' is outside -1e9..1e9"


# --- 5: SIGTERM and Ctrl-C -------------------------------------------------------------------------

SLOW_CONVERT = """
import sys, time
sys.path.insert(0, {root!r})
import unloc_stream.datasets.oxford as ox

_decode = ox.decode_velodyne_png


def _slow(frame):  # the decoder processes import this script too (spawn), so they are slow as well
    time.sleep(0.15)
    return _decode(frame)


ox.decode_velodyne_png = _slow
if __name__ == "__main__":
    from unloc_stream.cli.main import main
    sys.exit(main(sys.argv[1:]))
"""


def _decoders(pid: int) -> list[int]:
    """The spawn decoder processes whose parent is `pid`."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (entry / "cmdline").read_bytes()
        except (OSError, IndexError, ValueError):
            continue
        if ppid == pid and b"spawn_main" in cmdline:
            out.append(int(entry.name))
    return out


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
@pytest.mark.parametrize("sig, whom, code, last", [
    (signal.SIGTERM, "converter", 143, "unloc convert: terminated"),
    (signal.SIGTERM, "group", 143, "unloc convert: terminated"),
    (signal.SIGINT, "group", 130, "unloc: interrupted"),
    (signal.SIGKILL, "worker", 2, "unloc convert: error: a decoder process died before finishing its "
                                  "frames (killed, out of memory, or a crash); try --jobs 0 to decode in the "
                                  "writing process"),
])
def test_sigterm_and_ctrl_c_stop_cleanly(tmp_path, sig, whom, code, last):
    """SIGTERM to the converter (docker stop, kill) or to its process group (timeout), Ctrl-C (SIGINT to
    the group), a decoder killed: the decoders stop, no partial file or spool folder is left, no
    traceback."""
    write_oxford_sequence(tmp_path / "seq", duration_s=1.5, sensors=("velodyne_left",), with_gps=False,
                          with_vo=False, with_radar_odometry=False)
    script = tmp_path / "slow_convert.py"
    script.write_text(SLOW_CONVERT.format(root=str(ROOT)))
    out = tmp_path / "o.mcap"
    proc = subprocess.Popen(
        [sys.executable, str(script), "convert", "oxford", str(tmp_path / "seq"), "-o", str(out), "--jobs",
         "2", "--quiet"], stderr=subprocess.PIPE, text=True, start_new_session=True, cwd=tmp_path,
    )
    try:
        deadline = time.monotonic() + 60
        while not (Path(f"{out}.partial").exists() and len(_decoders(proc.pid)) == 2):
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
            time.sleep(0.05)
        workers = _decoders(proc.pid)
        time.sleep(0.3)
        if whom == "group":
            os.killpg(proc.pid, sig)
        else:
            os.kill(workers[0] if whom == "worker" else proc.pid, sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == code, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert err.strip().splitlines()[-1] == last
    assert not out.exists() and not Path(f"{out}.partial").exists()
    assert not list(spool.SHM_ROOT.glob(f"{spool.PREFIX}{proc.pid}-*"))
    assert not [w for w in workers if _running(w)]


def test_a_sigint_held_back_is_raised_on_leaving_not_lost():
    """While the pool starts a decoder process SIGINT is held back (the process then starts with it
    blocked): one that comes meanwhile, to this thread or to another, interrupts nothing inside and is
    raised on leaving; the handler and the signal mask are as before."""
    from unloc_stream.datasets.decoding import _sigint_held

    handler, mask = signal.getsignal(signal.SIGINT), signal.pthread_sigmask(signal.SIG_BLOCK, [])
    done = []
    with pytest.raises(KeyboardInterrupt), _sigint_held():
        signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)
        time.sleep(0.05)
        done.append("main")
    assert signal.getsignal(signal.SIGINT) is handler and signal.pthread_sigmask(signal.SIG_BLOCK, []) == mask
    # A process-directed SIGINT (the terminal's) goes to any thread that does not block it.
    stop = threading.Event()
    helper = threading.Thread(target=stop.wait, args=(30,))
    helper.start()
    try:
        with pytest.raises(KeyboardInterrupt), _sigint_held():
            signal.pthread_kill(helper.ident, signal.SIGINT)
            deadline = time.monotonic() + 0.3
            while time.monotonic() < deadline:  # Python code runs: a KeyboardInterrupt would come here
                pass
            done.append("other thread")
    finally:
        stop.set()
        helper.join()
    assert done == ["main", "other thread"]
    assert signal.getsignal(signal.SIGINT) is handler and signal.pthread_sigmask(signal.SIG_BLOCK, []) == mask


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
def test_ctrl_c_while_a_decoder_process_starts_stops_the_conversion(tmp_path, capsys, monkeypatch):
    """A Ctrl-C while the pool starts a decoder process was lost (SIGINT was ignored there, so that the
    process would start with it ignored): now it stops the conversion right after the start, exit 130,
    nothing left behind, the decoders waited for."""
    from concurrent.futures import ProcessPoolExecutor

    from unloc_stream.datasets import decoding

    class CtrlCWhileStarting(ProcessPoolExecutor):
        sent = False

        def submit(self, *args, **kwargs):  # the first submit starts the first decoder process
            if not CtrlCWhileStarting.sent:
                CtrlCWhileStarting.sent = True
                os.kill(os.getpid(), signal.SIGINT)  # to the process, as the terminal sends it
            return super().submit(*args, **kwargs)

    monkeypatch.setattr(decoding, "ProcessPoolExecutor", CtrlCWhileStarting)
    folder = _pcd_scans(tmp_path / "scans", [100.0, 100.1, 100.2])
    out = tmp_path / "o.mcap"
    rc = main(["convert", "pcd", str(folder), "--poses", str(tmp_path / "p.tum"), "--match", "time", "-o",
               str(out), "--jobs", "2", "--quiet"])
    err = capsys.readouterr().err
    assert CtrlCWhileStarting.sent
    assert (rc, err) == (130, "unloc: interrupted\n")
    assert not out.exists() and not Path(f"{out}.partial").exists()
    assert not list(spool.SHM_ROOT.glob(f"{spool.PREFIX}{os.getpid()}-*"))
    assert _decoders(os.getpid()) == []
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


# --- 6: the window first ---------------------------------------------------------------------------


def test_a_missing_file_outside_the_window_does_not_stop_the_conversion(seq, tmp_path, capsys):
    info = write_kitti_sequence(tmp_path / "d", frames=4, points=20)
    (info.root / "velodyne" / "000003.bin").unlink()
    out = tmp_path / "k.mcap"
    assert _convert("kitti", str(info.root), "-o", str(out), "--duration", "0.2") == 0
    assert len(read_all(out)["/lidar"]) == 2
    root, stamps = seq
    (root / "radar" / f"{stamps['radar'][-1]}.png").unlink()
    assert _convert("oxford", str(root), "-o", str(tmp_path / "o.mcap"), "--duration", "0.5") == 0
    err = _fail(capsys, "oxford", str(root), "-o", str(tmp_path / "o2.mcap"), "--start", "0.5")
    assert f"timestamp {stamps['radar'][-1]}: names a missing file" in err
    err = _fail(capsys, "oxford", str(root), "-o", str(tmp_path / "o3.mcap"), "--start", "0.5",
                "--sensors", "R", "--skip-bad")
    assert err == (f"unloc convert: error: {root}: every frame inside --start 0.5 to the end names a missing "
                   f"file; the first: {root / 'radar.timestamps'}: timestamp {stamps['radar'][-1]}: names a "
                   f"missing file {root / 'radar' / str(stamps['radar'][-1])}.png")


# --- 7, 8: output path, window wording -------------------------------------------------------------


def test_the_output_must_be_an_mcap_file_that_is_not_a_folder(seq, tmp_path, capsys):
    root, _ = seq
    (tmp_path / "d.mcap").mkdir()
    err = _fail(capsys, "oxford", str(root), "-o", str(tmp_path / "d.mcap"), "--force")
    assert err == f"unloc convert: error: {tmp_path / 'd.mcap'}: cannot write: it is a directory"
    before = (root / "radar.timestamps").read_bytes()
    err = _fail(capsys, "oxford", str(root), "-o", str(root / "radar.timestamps"), "--force")
    assert err == f"unloc convert: error: {root / 'radar.timestamps'}: output must end in .mcap"
    assert (root / "radar.timestamps").read_bytes() == before


def test_no_frames_in_the_window_says_to_the_end(seq, tmp_path, capsys):
    root, _ = seq
    err = _fail(capsys, "oxford", str(root), "-o", str(tmp_path / "o.mcap"), "--start", "100")
    assert err == (f"unloc convert: error: {root}: no frames inside --start 100.0 to the end (the frames of "
                   "the sensors converted span 1.0 s)")


# --- 9, 10, 11, 12: what is left out is said ------------------------------------------------------


def test_unlisted_files_and_a_missing_folder_are_warned_of(seq, tmp_path, capsys):
    root, stamps = seq
    shutil.copy(root / "radar" / f"{stamps['radar'][0]}.png", root / "radar" / "1547131046000000.png")
    shutil.rmtree(root / "velodyne_left")
    assert _convert("oxford", str(root), "-o", str(tmp_path / "o.mcap")) == 0
    err = capsys.readouterr().err.splitlines()
    n = len(stamps["velodyne_left"])
    assert err == [
        f"unloc convert: warning: {root / 'radar'}/: 1 file has no line in radar.timestamps (left out)",
        f"unloc convert: warning: {root / 'velodyne_left.timestamps'}: lists {n} frames but "
        f"{root / 'velodyne_left'}/ is missing (velodyne_left left out)",
    ]
    assert "/velodyne_left" not in read_all(tmp_path / "o.mcap")


def test_velodyne_auto_chooses_one_source_per_sensor(seq, tmp_path):
    root, stamps = seq
    out = tmp_path / "png.mcap"
    assert _convert("oxford", str(root), "-o", str(out), "--sensors", "L1") == 0
    assert {len(m.value.fields) for m in read_all(out)["/velodyne_left"]} == {6}  # x y z intensity ring time
    (root / "velodyne_left" / f"{stamps['velodyne_left'][3]}.png").unlink()
    out = tmp_path / "bin.mcap"
    assert _convert("oxford", str(root), "-o", str(out), "--sensors", "L1") == 0
    clouds = read_all(out)["/velodyne_left"]
    assert len(clouds) == len(stamps["velodyne_left"])
    assert {tuple(f.name for f in m.value.fields) for m in clouds} == {("x", "y", "z", "intensity")}


def test_incomplete_calibration_is_warned_of_or_refused(seq, tmp_path, capsys):
    root, _ = seq
    ext = {k: v for k, v in OXFORD_EXTRINSICS.items() if k not in ("velodyne_left", "stereo")}
    write_extrinsics(tmp_path / "ext", ext)
    out = tmp_path / "o.mcap"
    args = ["oxford", str(root), "-o", str(out), "--extrinsics", str(tmp_path / "ext")]
    assert _convert(*args) == 0
    assert capsys.readouterr().err.splitlines() == [
        f"unloc convert: warning: {tmp_path / 'ext'}: no velodyne_left.txt, stereo.txt, so velodyne_left, "
        "stereo_left, stereo_centre, stereo_right get no transform on /tf_static"]
    models = tmp_path / "models"
    models.mkdir()
    assert _convert("oxford", str(root), "-o", str(tmp_path / "m.mcap"), "--models", str(models)) == 0
    assert capsys.readouterr().err.splitlines() == [
        f"unloc convert: warning: {models}: no camera model stereo_wide_left.txt (stereo_left), "
        "stereo_narrow_left.txt (stereo_centre), stereo_wide_right.txt (stereo_right) (left out)"]
    write_camera_model(models, "stereo_narrow_left", 964.8, 964.8, 643.8, 484.4)
    text = (models / "stereo_narrow_left.txt").read_text().replace("964.8", "fx", 1)
    (models / "stereo_narrow_left.txt").write_text(text)
    err = _fail(capsys, "oxford", str(root), "-o", str(tmp_path / "m2.mcap"), "--models", str(models))
    assert err.startswith(f"unloc convert: error: {models / 'stereo_narrow_left.txt'}: line 1: expected 4 "
                          "numbers, 'fx fy cx cy', got 'fx ")


def test_sensors_naming_only_pose_channels_says_what_is_written(seq, tmp_path, capsys):
    root, _ = seq
    err = _fail(capsys, "oxford", str(root), "-o", str(tmp_path / "o.mcap"), "--sensors", "ins")
    assert err.endswith("--sensors ins: names no camera, LiDAR or radar; a conversion needs at least one "
                        "(with --sensors a pose channel is written only when named beside one, as in "
                        "--sensors radar,ins)")
    out = tmp_path / "r.mcap"
    assert _convert("oxford", str(root), "-o", str(out), "--sensors", "radar,ins") == 0
    topics = set(read_all(out))
    assert "/gps/ins" in topics and not {"/gps/gps", "/vo", "/radar_odometry"} & topics
    assert _convert("oxford", str(root), "-o", str(tmp_path / "s.mcap"), "--sensors", "radar,L1,stereo") == 0
    assert not {"/gps/ins", "/gps/gps", "/vo"} & set(read_all(tmp_path / "s.mcap"))


# --- 13: pcd scans of one time ---------------------------------------------------------------------


def test_pcd_scans_of_one_time_are_refused_or_skipped(tmp_path, capsys):
    folder = _pcd_scans(tmp_path / "scans", [321.2, 321.2, 321.3], names=["321.2", "321.20", "321.3"])
    poses = ["--poses", str(tmp_path / "p.tum"), "--match", "time"]
    err = _fail(capsys, "pcd", str(folder), "-o", str(tmp_path / "o.mcap"), *poses)
    assert err == (f"unloc convert: error: {folder / '321.20.pcd'}: --match time: its name gives the time of "
                   "321.2.pcd (321200000000 ns); one scan per time")
    out = tmp_path / "s.mcap"
    assert _convert("pcd", str(folder), "-o", str(out), *poses, "--skip-bad") == 0
    assert [m.log_time for m in read_all(out)["/lidar"]] == [321_200_000_000, 321_300_000_000]


# --- 14, 15: labels and recorded options -----------------------------------------------------------


def test_rates_are_labelled_and_only_the_datasets_options_recorded(tmp_path, capsys):
    info = write_kitti_sequence(tmp_path / "d", frames=3, points=20)
    out = tmp_path / "k.mcap"
    assert main(["convert", "kitti", str(info.root), "-o", str(out), "--jobs", "0"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert any(" | read " in line and line.endswith(" MB/s") for line in err if line.startswith("convert"))
    assert any(line.startswith(f"wrote {out}") and " MB/s written, " in line for line in err)
    options = json.loads(attachments(out)["unloc/convert.json"])["options"]
    assert options == {"chunk_size": 4 * 1024 * 1024, "compression": "none", "poses": None,
                       "time_offset": 0.0}
    out = tmp_path / "z.mcap"
    assert _convert("kitti", str(info.root), "-o", str(out), "--compression", "zstd") == 0
    assert json.loads(attachments(out)["unloc/convert.json"])["options"]["zstd_level"] == 3
    ox = write_oxford_sequence(tmp_path / "seq", duration_s=0.3, sensors=("radar",), with_gps=False,
                                with_radar_odometry=False)
    out = tmp_path / "o.mcap"
    assert _convert("oxford", str(ox.root), "-o", str(out)) == 0
    assert set(json.loads(attachments(out)["unloc/convert.json"])["options"]) == {
        "chunk_size", "compression", "extrinsics", "models", "velodyne", "radar_cartesian", "cart_resolution",
        "cart_width"}
