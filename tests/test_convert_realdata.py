"""The readers against the real files in tests/data/realdata: Navtech scans, Apollo PCDs, KITTI data."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tools.fixtures.kitti import TR_00  # noqa: E402
from tools.fixtures.mcap_dump import read_all  # noqa: E402
from tools.fixtures.oxford import write_timestamps  # noqa: E402
from tools.fixtures.realdata import REALDATA as REAL  # noqa: E402
from unloc_stream.cli.main import main  # noqa: E402
from unloc_stream.datasets import navtech  # noqa: E402
from unloc_stream.datasets.pcd import read_pcd  # noqa: E402

RADAR = sorted((REAL / "oxford-radar").glob("*.png"))
APOLLO = sorted((REAL / "apollo-southbay").glob("*.pcd"))


@pytest.mark.parametrize("path", RADAR, ids=lambda p: p.stem)
def test_real_radar_scan(path):
    scan = navtech.parse_png(path.read_bytes(), str(path))
    assert scan.timestamps_us.shape == (400,) and scan.fft.shape == (400, 3768)
    assert np.all(np.diff(scan.encoder.astype(int)) > 0)
    assert int(scan.timestamps_us[0]) == int(path.stem)
    assert np.all(np.diff(scan.timestamps_us) > 0)
    assert 0.24e6 < scan.timestamps_us[-1] - scan.timestamps_us[0] < 0.26e6


def test_real_radar_sequence_converts_bytes_unchanged(tmp_path):
    seq = tmp_path / "2019-01-10-14-36-48-radar-oxford-10k-partial"
    (seq / "radar").mkdir(parents=True)
    scans = [p for p in RADAR if p.stem.startswith("154713")]
    for p in scans:
        (seq / "radar" / p.name).symlink_to(p)
    write_timestamps(seq / "radar.timestamps", [int(p.stem) for p in scans])
    out = tmp_path / "real.mcap"
    assert (
        main(["convert", "oxford", str(seq), "-o", str(out), "--jobs", "0", "--quiet", "--radar-cartesian",
              "--follow-links"])  # the frames are links to the real files, outside the folder
        == 0
    )
    msgs = read_all(out)
    assert [m.log_time for m in msgs["/radar"]] == [int(p.stem) * 1000 for p in scans]
    assert [m.value.data for m in msgs["/radar"]] == [p.read_bytes() for p in scans]
    import cv2

    preview = cv2.imdecode(
        np.frombuffer(msgs["/radar/cartesian"][0].value.data, np.uint8), cv2.IMREAD_UNCHANGED
    )
    assert preview.shape == (501, 501) and preview.max() == 255


def test_real_radar_to_frame():
    from unloc_stream.mcap.decode import CompressedImageMsg
    from unloc_stream.sensor_frames import to_frame

    path = RADAR[0]
    msg = CompressedImageMsg(
        timestamp_ns=int(path.stem) * 1000, frame_id="radar", data=path.read_bytes(), format="png"
    )
    frame = to_frame("R", msg)
    assert frame.fft.dtype == np.float32 and frame.fft.shape == (400, 3768)
    assert frame.fft.min() >= 0.0 and frame.fft.max() <= 1.0 and frame.resolution_m == 0.0432
    np.testing.assert_allclose(frame.azimuths[:2], np.array([13, 27]) / 5600 * 2 * np.pi)
    assert frame.timestamp_ns == int(path.stem) * 1000


@pytest.mark.parametrize("path", APOLLO, ids=lambda p: p.stem)
def test_real_apollo_scan_has_its_points_count(path):
    data = path.read_bytes()
    header = data[:400].decode("ascii", "replace")
    points = int(header.split("POINTS ")[1].split()[0])
    cloud = read_pcd(data, str(path))
    assert points > 100_000 and cloud.shape == (points,)
    assert cloud.dtype.names == ("x", "y", "z", "intensity", "timestamp")
    assert cloud["intensity"].min() >= 13 and np.ptp(cloud["timestamp"]) == pytest.approx(0.1, abs=0.01)


def test_real_apollo_session_converts(tmp_path):
    session = tmp_path / "TestData" / "SunnyvaleBigloop" / "2018-10-03"
    (session / "pcds").mkdir(parents=True)
    (session / "poses").mkdir()
    rows = []
    for k, p in enumerate(APOLLO, start=1):
        (session / "pcds" / f"{k}.pcd").symlink_to(p)
        rows.append(f"{k} {1222500000.0 + k:.6f} {k * 28.5} 0 0 0 0 0 1")
    (session / "poses" / "gt_poses.txt").write_text("\n".join(rows) + "\n")
    out = tmp_path / "apollo.mcap"
    assert main(["convert", "apollo", str(session), "-o", str(out), "--jobs", "0", "--quiet",
                 "--follow-links"]) == 0
    msgs = read_all(out)
    for m, p in zip(msgs["/lidar"], APOLLO, strict=True):
        points = int(p.read_bytes()[:400].split(b"POINTS ")[1].split()[0])
        assert len(m.value.data) // m.value.point_stride == points
        assert m.value.data == read_pcd(p.read_bytes(), str(p)).tobytes()


def test_real_kitti_scan_and_poses(tmp_path):
    seq = tmp_path / "dataset" / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    real = REAL / "kitti-velodyne" / "semantickitti_seq00_000000_50pts.bin"
    (seq / "velodyne" / "000000.bin").symlink_to(real)
    (seq / "velodyne" / "000001.bin").symlink_to(REAL / "kitti-velodyne" / "kitti_object_000008_fov.bin")
    times = (REAL / "kitti-poses" / "KITTI_00_gt_times.txt").read_text().splitlines()[:2]
    (seq / "times.txt").write_text("\n".join(times) + "\n")
    (seq / "calib.txt").write_text("Tr: " + " ".join(f"{v:.12e}" for v in TR_00.ravel()) + "\n")
    poses = (REAL / "kitti-poses" / "KITTI_00_gt.txt").read_text().splitlines()[:2]
    (tmp_path / "dataset" / "poses").mkdir()
    (tmp_path / "dataset" / "poses" / "00.txt").write_text("\n".join(poses) + "\n")
    out = tmp_path / "kitti.mcap"
    assert main(["convert", "kitti", str(seq), "-o", str(out), "--jobs", "0", "--quiet",
                 "--follow-links"]) == 0
    msgs = read_all(out)
    assert len(msgs["/lidar"][0].value.data) == real.stat().st_size == 50 * 16
    assert msgs["/lidar"][0].value.data == real.read_bytes()
    assert len(msgs["/lidar"][1].value.data) // 16 == 17238
    p = msgs["/ground_truth/lidar"][0].value.pose.position
    assert abs(p.x) < 1e-3 and abs(p.y) < 1e-3 and abs(p.z) < 1e-3  # frame 0 is the origin
    # Frame 1 moved forward: in the LiDAR frame (x forward) x grows, in cam0 it was z.
    cam_t = np.array([float(v) for v in poses[1].split()]).reshape(3, 4)[:, 3]
    p1 = msgs["/ground_truth/lidar"][1].value.pose.position
    assert p1.x == pytest.approx(cam_t[2], abs=0.02) and np.hypot(p1.x, p1.y) == pytest.approx(
        np.linalg.norm(cam_t), abs=0.02
    )
