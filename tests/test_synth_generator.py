"""The synthetic town generator: deterministic, in the real Oxford layout, accepted by the converter."""

from __future__ import annotations

import filecmp
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tools.fixtures.oxford import INS_HEADER, VO_HEADER  # noqa: E402
from tools.synth.camera import image_rays  # noqa: E402
from tools.synth.drive import DriveSpec, build_world, generate  # noqa: E402
from tools.synth.rig import vehicle_from_sensor  # noqa: E402
from unloc_core.geometry import invert_se3, se3_from_xyzrpy  # noqa: E402

TINY = DriveSpec(seed=3, drive="tiny", duration_s=1.2, image_width=32, image_height=24, lidar_columns=48)


@pytest.fixture(scope="module")
def tiny_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One tiny drive, generated once for the module."""
    return generate(TINY, tmp_path_factory.mktemp("synth"), workers=1)


def _names(folder: Path) -> list[int]:
    return sorted(int(p.stem) for p in folder.iterdir())


def _stamps(path: Path) -> list[int]:
    lines = path.read_text().splitlines()
    assert all(line.endswith(" 1") and len(line.split(" ")) == 2 for line in lines)
    return [int(line.split(" ")[0]) for line in lines]


def test_same_seed_and_drive_give_the_same_bytes(tiny_drive: Path, tmp_path: Path) -> None:
    again = generate(TINY, tmp_path, workers=2)
    assert again.name == tiny_drive.name
    assert again.name.endswith("-radar-oxford-10k") and again.name.startswith("2019-01-")
    files = sorted(p.relative_to(tiny_drive) for p in tiny_drive.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    assert len(files) > 50
    _, mismatch, errors = filecmp.cmpfiles(tiny_drive, again, [str(f) for f in files], shallow=False)
    assert mismatch == [] and errors == []


def test_another_drive_shares_the_town_but_not_its_cars() -> None:
    a = build_world(DriveSpec(seed=3, drive="a", duration_s=1)).town
    b = build_world(DriveSpec(seed=3, drive="b", duration_s=1)).town
    buildings_a = a.box_lo[a.box_kind == 0]
    assert np.array_equal(buildings_a, b.box_lo[b.box_kind == 0])
    assert len(buildings_a) > 200
    cars_a = {tuple(np.round(c, 3)) for c in a.box_lo[a.box_kind == 1]}
    cars_b = {tuple(np.round(c, 3)) for c in b.box_lo[b.box_kind == 1]}
    assert cars_a != cars_b and len(cars_a & cars_b) > 20


def test_radar_scans_have_the_navtech_layout(tiny_drive: Path) -> None:
    names = _names(tiny_drive / "radar")
    assert names == _stamps(tiny_drive / "radar.timestamps") and len(names) == 4
    for name in names:
        img = cv2.imread(str(tiny_drive / "radar" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        assert img.shape == (400, 3779) and img.dtype == np.uint8
        times = np.ascontiguousarray(img[:, :8]).view("<i8").ravel()
        assert times[0] == name
        steps = np.diff(times)
        assert (steps > 0).all() and 500 < steps.mean() < 760 and steps.std() > 300
        encoder = np.ascontiguousarray(img[:, 8:10]).view("<u2").ravel()
        assert np.array_equal(encoder, 13 + 14 * np.arange(400))
        assert (img[:, 10] == 255).all()
        assert img[:, 11:].max() <= 136 and 3 < np.median(img[:, 11:]) < 20
    gaps = np.diff(names)
    assert (np.abs(gaps - 252_800) < 1000).all()


def test_velodyne_cameras_and_timestamps(tiny_drive: Path) -> None:
    for lidar in ("velodyne_left", "velodyne_right"):
        names = _names(tiny_drive / lidar)
        assert names == _stamps(tiny_drive / f"{lidar}.timestamps")
        assert len(names) in (23, 24) and np.allclose(np.diff(names), 50_000, atol=50)
        img = cv2.imread(str(tiny_drive / lidar / f"{names[3]}.png"), cv2.IMREAD_UNCHANGED)
        assert img.shape == (106, 48)
        times = np.ascontiguousarray(img[98:106].T).view("<i8").ravel()
        assert times[0] == names[3] and (np.diff(times) > 0).all()
    for cam in ("mono_left", "mono_right", "mono_rear"):
        names = _names(tiny_drive / cam)
        assert names == _stamps(tiny_drive / f"{cam}.timestamps")
        assert len(names) in (13, 14) and np.allclose(np.diff(names), 90_090, atol=400)
        img = cv2.imread(str(tiny_drive / cam / f"{names[0]}.png"), cv2.IMREAD_UNCHANGED)
        assert img.shape == (24, 32) and img.dtype == np.uint8
        # rggb: the red sites of a daylight street are not the blue sites.
        assert img[0::2, 0::2].mean() != img[1::2, 1::2].mean()


def test_ins_rows_are_the_ins_frame_of_the_true_motion(tiny_drive: Path) -> None:
    lines = (tiny_drive / "gps" / "ins.csv").read_text().splitlines()
    assert lines[0] == INS_HEADER
    rows = [line.split(",") for line in lines[1:]]
    assert all(len(r) == 15 and r[1] == "INS_SOLUTION_GOOD" and r[8] == "30U" for r in rows)
    t = np.array([int(r[0]) for r in rows])
    assert np.allclose(np.diff(t), 20_000, atol=80)
    vals = np.array([[float(v) for v in (r[5], r[6], r[7], r[12], r[13], r[14])] for r in rows])
    assert np.allclose(vals[:, 2], -np.array([float(r[4]) for r in rows]))
    assert abs(vals[0, 0] - 5735848) < 500 and abs(vals[0, 1] - 620057) < 500
    assert abs(float(rows[0][2]) - 51.76) < 0.01 and abs(float(rows[0][3]) + 1.26) < 0.01
    world = build_world(TINY)
    t_s = (t - TINY.start_time_us()) / 1e6
    rot, pos = world.traj.pose(t_s)
    g_vi = vehicle_from_sensor("ins")
    for k in range(0, len(rows), 17):
        T_ins = se3_from_xyzrpy(vals[k] - np.array([5735848.358489, 620057.410348, -114.24, 0, 0, 0]))
        T_veh = T_ins @ invert_se3(g_vi)
        assert np.allclose(T_veh[:3, 3], pos[k], atol=1e-6)
        assert np.allclose(T_veh[:3, :3], rot[k], atol=1e-9)
    speed = np.hypot(*np.array([[float(r[9]), float(r[10])] for r in rows]).T)
    assert 3 < speed.mean() < 11
    vo = (tiny_drive / "vo" / "vo.csv").read_text().splitlines()
    assert vo[0] == VO_HEADER and len(vo) > 15


def test_mono_extrinsics_are_inverted_and_velodynes_face_back() -> None:
    forward = np.array([1.0, 0.0, 0.0])
    assert (vehicle_from_sensor("mono_left")[:3, :3] @ forward)[1] < -0.8
    assert (vehicle_from_sensor("mono_right")[:3, :3] @ forward)[1] > 0.8
    assert (vehicle_from_sensor("mono_rear")[:3, :3] @ forward)[0] < -0.9
    assert vehicle_from_sensor("mono_left")[1, 3] < -0.3
    assert (vehicle_from_sensor("velodyne_left")[:3, :3] @ forward)[0] < -0.99


def test_converter_accepts_the_drive(tiny_drive: Path, tmp_path: Path) -> None:
    out = tmp_path / "tiny.mcap"
    res = subprocess.run([sys.executable, "-m", "unloc_stream", "convert", "oxford", str(tiny_drive), "-o",
                          str(out), "--quiet", "--models", str(tiny_drive / "models")],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    from unloc_stream.mcap.reader import McapReader, decode

    with McapReader(out) as r:
        counts = {c.topic: c.count for c in r.channels()}
        cal = decode(next(iter(r.messages(topics=["/mono_left/calibration"]))))
    # The pinhole the renderer casts its rays with: the ray of pixel (5, 7) projects back onto it.
    assert counts["/mono_left/calibration"] == counts["/mono_left"]
    assert cal.frame_id == "mono_left_optical" and (cal.width, cal.height) == (32, 24)
    ray_cam = image_rays(32, 24).reshape(24, 32, 3)[7, 5]  # camera frame x forward, y right, z down
    ray_optical = np.array([ray_cam[1], ray_cam[2], ray_cam[0]])
    u, v, w = np.asarray(cal.K, dtype=np.float64).reshape(3, 3) @ ray_optical
    assert (u / w, v / w) == pytest.approx((5.0, 7.0), abs=1e-9)
    assert counts["/radar"] == 4 and counts["/mono_rear"] >= 13
    assert counts["/velodyne_left"] == len(_names(tiny_drive / "velodyne_left"))
    assert counts["/unloc/samples"] >= 3 and counts["/gps/ins"] > 100


def test_bad_arguments_fail_with_one_line_and_leave_nothing(tmp_path: Path) -> None:
    script = ROOT / "tools" / "synth" / "generate.py"
    res = subprocess.run([sys.executable, str(script), "--out", str(tmp_path),
                          "--drive", "x", "--duration", "1", "--lidar-columns", "100"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0 and "multiple of 12" in res.stderr
    assert list(tmp_path.iterdir()) == []
