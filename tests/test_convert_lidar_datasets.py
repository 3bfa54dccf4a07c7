"""`unloc convert apollo|kitti|pcd`: exact points and times, pose-table ground truth, bad input."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from mcap_chunks import chunks, zstd_at
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tools.fixtures.apollo import write_apollo_session  # noqa: E402
from tools.fixtures.kitti import write_kitti_sequence  # noqa: E402
from tools.fixtures.mcap_dump import cloud_points, read_all  # noqa: E402
from tools.fixtures.pcd import drive, scan_points, write_kitti_poses, write_pcd, write_pose_csv, write_tum  # noqa: E402
from unloc_stream.cli.main import main  # noqa: E402


def _pose(m) -> tuple[np.ndarray, np.ndarray]:
    p, q = m.value.pose.position, m.value.pose.orientation
    return np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w])


def _convert(*args: str) -> int:
    return main(["convert", *args, "--jobs", "0", "--quiet"])


def _fail(capsys, *args: str) -> str:
    out = Path(args[2])
    rc = _convert(*args)
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert not out.exists() and not Path(str(out) + ".partial").exists()
    assert len(err.splitlines()) == 1
    return err


def test_apollo_exact_points_times_and_poses(tmp_path):
    info = write_apollo_session(tmp_path / "TestData" / "Route" / "2018-10-03", frames=4)
    out = tmp_path / "a.mcap"
    assert _convert("apollo", str(tmp_path / "TestData"), "-o", str(out)) == 0
    msgs = read_all(out)
    want_ns = [int(t.replace(".", "")) * 1000 for t in info.times]
    assert [m.log_time for m in msgs["/lidar"]] == want_ns
    for fid, m in zip(info.ids, msgs["/lidar"], strict=True):
        from pypcd4 import PointCloud

        ref = PointCloud.from_path(info.root / "pcds" / f"{fid}.pcd").pc_data
        pts = cloud_points(m.value)
        assert [f.name for f in m.value.fields] == ["x", "y", "z", "intensity", "timestamp"]
        assert pts.tobytes() == ref.tobytes()  # NaNs included, bit for bit
        assert np.isnan(pts["x"]).any()
    for k, m in enumerate(msgs["/ground_truth/lidar"]):
        p, q = _pose(m)
        np.testing.assert_allclose(p, info.xyz[k], atol=1e-9)
        assert abs(np.dot(q, info.quat[k])) == pytest.approx(1.0, abs=1e-12)
    samples = [m.value for m in msgs["/unloc/samples"]]
    assert [s["anchor"] for s in samples] == ["lidar"] * 4 and samples[2]["source"] == "poses"


def test_apollo_bad_input(tmp_path, capsys):
    info = write_apollo_session(tmp_path / "s", frames=3, points=2000)
    scan = info.root / "pcds" / "2.pcd"
    data = scan.read_bytes()
    scan.write_bytes(data.replace(b"POINTS 2000", b"POINTS 2x00"))
    err = _fail(capsys, "apollo", str(info.root), "-o", str(tmp_path / "o.mcap"))
    assert str(scan) in err and "POINTS" in err
    head_end = data.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    scan.write_bytes(data[: head_end + 500])
    err = _fail(capsys, "apollo", str(info.root), "-o", str(tmp_path / "o.mcap"))
    assert str(scan) in err and f"byte {head_end + 500}: compressed block is" in err
    scan.write_bytes(data.replace(b"FIELDS x y z", b"FIELDZ x y z"))
    err = _fail(capsys, "apollo", str(info.root), "-o", str(tmp_path / "o.mcap"))
    assert "unknown PCD header line" in err and "byte 0" not in err
    scan.unlink()
    err = _fail(capsys, "apollo", str(info.root), "-o", str(tmp_path / "o.mcap"))
    assert "gt_poses.txt: line 2: names a missing file" in err
    empty = tmp_path / "empty"
    empty.mkdir()
    err = _fail(capsys, "apollo", str(empty), "-o", str(tmp_path / "o.mcap"))
    assert "expected an Apollo-SouthBay session folder" in err


def test_apollo_skip_bad_scan(tmp_path, capsys):
    info = write_apollo_session(tmp_path / "s", frames=3, points=2000)
    (info.root / "pcds" / "3.pcd").write_bytes(b"# .PCD v0.7\nVERSION 0.7\n")
    out = tmp_path / "o.mcap"
    assert main(["convert", "apollo", str(info.root), "-o", str(out), "--jobs", "0", "--skip-bad"]) == 0
    assert "skipped 1 bad input(s)" in capsys.readouterr().err
    assert len(read_all(out)["/lidar"]) == 2


def test_skip_bad_leaves_out_pose_and_time_rows_and_keeps_the_rest_paired(tmp_path, capsys):
    # KITTI: line 2 of times.txt is bad, so scan 1 goes; scan 2 keeps its own time and pose.
    kitti = write_kitti_sequence(tmp_path / "k", frames=4)
    lines = (kitti.root / "times.txt").read_text().splitlines()
    (kitti.root / "times.txt").write_text("\n".join([lines[0], "abc", *lines[2:]]) + "\n")
    out = tmp_path / "k.mcap"
    assert _convert("kitti", str(kitti.root), "-o", str(out), "--skip-bad") == 0
    msgs = read_all(out)
    kept = (0, 2, 3)
    assert [m.log_time for m in msgs["/lidar"]] == [round(float(f"{kitti.times[k]:e}") * 1e9) for k in kept]
    np.testing.assert_array_equal(cloud_points(msgs["/lidar"][1].value)["x"], kitti.points[2][:, 0])
    gt = _pose(msgs["/ground_truth/lidar"][1])[0]
    np.testing.assert_allclose(gt, kitti.lidar_poses[2, :3, 3], atol=1e-5)
    err = _fail(capsys, "kitti", str(kitti.root), "-o", str(tmp_path / "o.mcap"))
    assert "times.txt: line 2: not a time 'abc'" in err
    # Apollo: a malformed gt_poses.txt row takes its scan with it.
    apollo = write_apollo_session(tmp_path / "a", frames=4, points=500)
    rows = (apollo.root / "poses" / "gt_poses.txt").read_text().splitlines()
    rows[1] = rows[1].split()[0] + " abc 0 0 0 0 0 0 1"
    (apollo.root / "poses" / "gt_poses.txt").write_text("\n".join(rows) + "\n")
    out = tmp_path / "a.mcap"
    assert main(["convert", "apollo", str(apollo.root), "-o", str(out), "--jobs", "0", "--skip-bad"]) == 0
    assert "skipped 1 bad input(s)" in capsys.readouterr().err
    got = read_all(out)
    assert [m.log_time for m in got["/lidar"]] == [int(t.replace(".", "")) * 1000
                                                    for k, t in enumerate(apollo.times) if k != 1]
    # pcd, paired by order: the scan of the bad TUM row goes, the next scan keeps the next row's pose.
    folder, xyz, quat, times = _pcd_folder(tmp_path)
    write_tum(tmp_path / "p.tum", times, xyz, quat)
    tum = (tmp_path / "p.tum").read_text().splitlines()
    tum[1] = "1700000000.1 x 0 0 0 0 0 1"
    (tmp_path / "p.tum").write_text("\n".join(tum) + "\n")
    out = tmp_path / "p.mcap"
    assert _convert("pcd", str(folder), "-o", str(out), "--poses", str(tmp_path / "p.tum"), "--skip-bad") == 0
    gt = read_all(out)["/ground_truth/lidar"]
    assert len(gt) == 3
    np.testing.assert_allclose(_pose(gt[1])[0], xyz[2], atol=1e-9)


def test_kitti_points_and_lidar_frame_poses(tmp_path):
    info = write_kitti_sequence(tmp_path / "dataset", frames=4)
    out = tmp_path / "k.mcap"
    assert _convert("kitti", str(info.root), "-o", str(out), "--time-offset", "1317000000") == 0
    msgs = read_all(out)
    assert [m.log_time for m in msgs["/lidar"]] == [
        1317000000 * 10**9 + round(t * 1e9) for t in [float(f"{t:e}") for t in info.times]
    ]
    for pts_ref, m in zip(info.points, msgs["/lidar"], strict=True):
        pts = cloud_points(m.value)
        np.testing.assert_array_equal(np.stack([pts[n] for n in ("x", "y", "z", "intensity")], 1), pts_ref)
    for k, m in enumerate(msgs["/ground_truth/lidar"]):
        p, q = _pose(m)
        np.testing.assert_allclose(p, info.lidar_poses[k, :3, 3], atol=1e-5)
        r = Rotation.from_quat(q).as_matrix()
        np.testing.assert_allclose(r, info.lidar_poses[k, :3, :3], atol=1e-5)
    cams = {m.value.child_frame_id for m in msgs["/tf_static"]}
    assert cams == {"lidar", "camera_0"}


def test_zstd_level_of_a_conversion(tmp_path):
    """--compression zstd compresses at zstd's level 3 unless --zstd-level says otherwise; same messages."""
    info = write_kitti_sequence(tmp_path / "dataset", frames=4)
    files = {level: tmp_path / f"k{level}.mcap" for level in (3, 1)}
    zstd = ("--compression", "zstd")
    assert _convert("kitti", str(info.root), "-o", str(files[3]), *zstd) == 0
    assert _convert("kitti", str(info.root), "-o", str(files[1]), *zstd, "--zstd-level", "1") == 0
    for level, path in files.items():
        found = chunks(path)
        assert found and all(zstd_at(c, level) for c in found)
        assert not any(zstd_at(c, 4 - level) for c in found)  # the levels' bytes differ: the check can fail
    one, three = ({t: [m.data for m in v] for t, v in read_all(files[k]).items()} for k in (1, 3))
    assert one == three


def test_default_jobs_follow_the_dataset(tmp_path, capsys):
    """KITTI scans are decoded in the writing process by default; Apollo's in one process per core."""
    import os

    kitti = write_kitti_sequence(tmp_path / "dataset", frames=3)
    assert main(["convert", "kitti", str(kitti.root), "-o", str(tmp_path / "k.mcap")]) == 0
    assert "decoded here)" in capsys.readouterr().err
    apollo = write_apollo_session(tmp_path / "apollo", frames=3, points=200)
    assert main(["convert", "apollo", str(apollo.root), "-o", str(tmp_path / "a.mcap")]) == 0
    cores = len(os.sched_getaffinity(0))
    assert f"{cores} decoder process{'es' if cores > 1 else ''})" in capsys.readouterr().err
    assert main(["convert", "kitti", str(kitti.root), "-o", str(tmp_path / "k2.mcap"), "--jobs", "1"]) == 0
    assert "1 decoder process)" in capsys.readouterr().err


def test_kitti_bad_input(tmp_path, capsys):
    info = write_kitti_sequence(tmp_path / "d", frames=3, points=20)
    scan = info.root / "velodyne" / "000001.bin"
    scan.write_bytes(scan.read_bytes()[:-4])
    err = _fail(capsys, "kitti", str(info.root), "-o", str(tmp_path / "o.mcap"))
    assert str(scan) in err and "byte 316: size is not a multiple of 16" in err
    scan.unlink()
    err = _fail(capsys, "kitti", str(info.root), "-o", str(tmp_path / "o.mcap"))
    assert "times.txt: line 2: names a missing file" in err
    (info.root / "times.txt").write_text("0.0\n0.2\n0.1\n")
    err = _fail(capsys, "kitti", str(info.root), "-o", str(tmp_path / "o.mcap"))
    assert "times.txt: line 3: time goes backwards (100000000 ns after 200000000)" in err
    err = _fail(capsys, "kitti", str(info.root), "-o", str(tmp_path / "o.mcap"), "--compression", "zstd",
                "--zstd-level", "99")
    assert "--zstd-level 99: must be within -7..22" in err
    no_tr = write_kitti_sequence(tmp_path / "e", frames=2, points=20, with_tr=False)
    err = _fail(capsys, "kitti", str(no_tr.root), "-o", str(tmp_path / "o.mcap"))
    assert "calib.txt: no 'Tr:' line" in err


def _pcd_folder(tmp_path: Path, n: int = 4) -> tuple[Path, np.ndarray, np.ndarray, list[float]]:
    rng = np.random.default_rng(3)
    folder = tmp_path / "scans"
    times = [1700000000.0 + 0.1 * k for k in range(n)]
    for t in times:
        cols = scan_points(300, t, rng)[:4]
        write_pcd(
            folder / f"{t:.6f}.pcd",
            cols,
            ("x", "y", "z", "intensity"),
            (np.float32, np.float32, np.float32, np.uint8),
            encoding="binary",
        )
    xyz, quat = drive(n, rng)
    return folder, xyz, quat, times


def test_pcd_folder_tum_by_order_and_by_time(tmp_path):
    folder, xyz, quat, times = _pcd_folder(tmp_path)
    write_tum(tmp_path / "poses.tum", times, xyz, quat)
    out = tmp_path / "p.mcap"
    assert _convert("pcd", str(folder), "-o", str(out), "--poses", str(tmp_path / "poses.tum")) == 0
    msgs = read_all(out)
    assert [m.log_time for m in msgs["/lidar"]] == [round(t * 1e6) * 1000 for t in times]
    np.testing.assert_allclose(_pose(msgs["/ground_truth/lidar"][2])[0], xyz[2], atol=1e-9)
    # By time: poses every 0.2 s, scans every 0.1 s → the odd scans are interpolated half way.
    write_tum(
        tmp_path / "sparse.tum",
        [*times[::2], times[-1] + 0.1],
        np.vstack([xyz[::2], xyz[-1:] + 1]),
        np.vstack([quat[::2], quat[-1:]]),
    )
    out2 = tmp_path / "t.mcap"
    assert (
        _convert(
            "pcd", str(folder), "-o", str(out2), "--poses", str(tmp_path / "sparse.tum"), "--match", "time"
        )
        == 0
    )
    gt = read_all(out2)["/ground_truth/lidar"]
    np.testing.assert_allclose(_pose(gt[1])[0], (xyz[0] + xyz[2]) / 2, atol=1e-9)


def test_poses_that_miss_every_frame_warn_and_bad_numbers_are_refused(tmp_path, capsys):
    folder, xyz, quat, times = _pcd_folder(tmp_path)
    write_tum(tmp_path / "far.tum", [t + 1000.0 for t in times], xyz, quat)
    out = tmp_path / "far.mcap"
    poses = ["--poses", str(tmp_path / "far.tum")]
    assert _convert("pcd", str(folder), "-o", str(out), *poses, "--match", "time") == 0
    assert capsys.readouterr().err.strip() == (
        f"unloc convert: warning: {out}: 0 samples, so nothing to train or score on: no frame falls "
        "within the pose table's times (check --time-unit and the table)")
    for option, value, message in (("--chunk-size", "0", "--chunk-size 0: must be at least 1 byte"),
                                   ("--max-gap", "-1", "--max-gap -1.0: must be a finite number of "
                                    "seconds, 0 (no limit) or more"),
                                   ("--start", "-5", "--start -5.0: must be a finite number of seconds, "
                                    "0 or more"),
                                   ("--duration", "nan", "--duration nan: must be a finite number of "
                                    "seconds > 0"),
                                   ("--zstd-level", "5", "--zstd-level 5 is for --compression zstd")):
        err = _fail(capsys, "pcd", str(folder), "-o", str(tmp_path / "o.mcap"), *poses, option, value)
        assert message in err


def test_pcd_folder_kitti_and_csv_poses(tmp_path, capsys):
    folder, xyz, quat, times = _pcd_folder(tmp_path, n=3)
    mats = np.tile(np.eye(4), (3, 1, 1))
    mats[:, :3, :3] = Rotation.from_quat(quat).as_matrix()
    mats[:, :3, 3] = xyz
    write_kitti_poses(tmp_path / "p.txt", mats)
    out = tmp_path / "k.mcap"
    assert (
        _convert(
            "pcd",
            str(folder),
            "-o",
            str(out),
            "--poses",
            str(tmp_path / "p.txt"),
            "--pose-format",
            "kitti",
            "--rate",
            "5",
        )
        == 0
    )
    msgs = read_all(out)
    assert [m.log_time for m in msgs["/lidar"]] == [0, 200_000_000, 400_000_000]
    np.testing.assert_allclose(_pose(msgs["/ground_truth/lidar"][1])[0], xyz[1], rtol=1e-6)
    rows = [[int(t * 1e6), *p, *q] for t, p, q in zip(times, xyz, quat, strict=True)]
    write_pose_csv(tmp_path / "p.csv", ["time_us", "px", "py", "pz", "qx", "qy", "qz", "qw"], rows)
    out = tmp_path / "c.mcap"
    assert (
        _convert(
            "pcd",
            str(folder),
            "-o",
            str(out),
            "--poses",
            str(tmp_path / "p.csv"),
            "--pose-format",
            "csv",
            "--csv-columns",
            "time_us,px,py,pz,qx,qy,qz,qw",
            "--time-unit",
            "us",
        )
        == 0
    )
    np.testing.assert_allclose(_pose(read_all(out)["/ground_truth/lidar"][2])[0], xyz[2], atol=1e-9)
    write_pose_csv(tmp_path / "bad.csv", ["t", "x"], [[1, 2]])
    err = _fail(
        capsys,
        "pcd",
        str(folder),
        "-o",
        str(tmp_path / "o.mcap"),
        "--poses",
        str(tmp_path / "bad.csv"),
        "--pose-format",
        "csv",
    )
    assert "bad.csv: line 1: header lacks column(s) timestamp, y, z" in err
    err = _fail(capsys, "pcd", str(folder), "-o", str(tmp_path / "o.mcap"), "--poses",
                str(tmp_path / "p.csv"), "--pose-format", "csv", "--csv-columns", "time_us,px,py")
    assert "--csv-columns: 3 name(s) (time_us,px,py), expected 8" in err
    err = _fail(capsys, "pcd", str(folder), "-o", str(tmp_path / "o.mcap"))
    assert "needs --poses FILE" in err


def test_conversion_imports_no_slow_libraries(tmp_path):
    """A LiDAR-only conversion starts without scipy, OpenCV, jsonschema or torch (seconds on a slow host)."""
    import subprocess

    info = write_kitti_sequence(tmp_path / "dataset", frames=2)
    args = ["convert", "kitti", str(info.root), "-o", str(tmp_path / "k.mcap"), "--quiet"]
    code = (
        f"import sys; from unloc_stream.cli.main import main; rc = main({args!r}); "
        "print(rc, sorted({m.split('.')[0] for m in sys.modules} & {'scipy', 'cv2', 'jsonschema', 'torch'}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.stdout.split() == ["0", "[]"], out.stdout + out.stderr
