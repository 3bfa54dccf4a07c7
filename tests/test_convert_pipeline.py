"""The shared conversion engine: parallel decode gives byte-identical files, schemas, readers, frames."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tools.fixtures.mcap_dump import summary  # noqa: E402
from tools.fixtures.oxford_sequence import write_oxford_sequence  # noqa: E402
from unloc_stream.cli.main import main  # noqa: E402
from unloc_stream.datasets.groundtruth import Trajectory, build_samples, frame_poses  # noqa: E402


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipe") / "seq"
    write_oxford_sequence(
        root, duration_s=0.8, sensors=("radar", "velodyne_left", "mono_left", "stereo"), with_gps=False
    )
    return root


def test_parallel_decode_is_byte_identical(seq, tmp_path, capsys):
    one, two = tmp_path / "one.mcap", tmp_path / "two.mcap"
    assert main(["convert", "oxford", str(seq), "-o", str(one), "--jobs", "0", "--quiet"]) == 0
    assert (
        main(["convert", "oxford", str(seq), "-o", str(two), "--jobs", "2", "--chunk-size", "4194304"]) == 0
    )
    err = capsys.readouterr().err
    assert "frames/s" in err and "MB/s" in err and "wrote" in err
    assert one.read_bytes() == two.read_bytes()
    assert main(["convert", "oxford", str(seq), "-o", str(two), "--jobs", "0", "--quiet"]) == 2
    assert "exists (use --force" in capsys.readouterr().err


def test_schemas_are_foxglove_and_independent_tools_accept(seq, tmp_path):
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from google.protobuf.descriptor_pb2 import FileDescriptorSet

    out = tmp_path / "f.mcap"
    assert (
        main(
            ["convert", "oxford", str(seq), "-o", str(out), "--jobs", "0", "--quiet", "--compression", "zstd"]
        )
        == 0
    )
    s = summary(out)
    names = {sc.name: sc for sc in s.schemas.values()}
    assert {
        "foxglove.PointCloud",
        "foxglove.RawImage",
        "foxglove.CompressedImage",
        "foxglove.PoseInFrame",
        "foxglove.FrameTransform",
        "foxglove.LocationFix",
        "unloc.Sample",
    } <= set(names)
    fds = FileDescriptorSet.FromString(names["foxglove.PointCloud"].data)
    assert PointCloud.DESCRIPTOR.file.name in [f.name for f in fds.file]
    assert s.statistics.message_count == sum(s.statistics.channel_message_counts.values())
    cli = shutil.which("pymcap-cli") or str(Path(sys.executable).parent / "pymcap-cli")
    done = subprocess.run([cli, "doctor", str(out)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr


def test_unloc_reader_and_to_frame(seq, tmp_path):
    import cv2

    from unloc_stream.mcap.reader import McapReader, decode
    from unloc_stream.sensor_frames import to_frame

    out = tmp_path / "r.mcap"
    assert main(["convert", "oxford", str(seq), "-o", str(out), "--jobs", "0", "--quiet"]) == 0
    seen = set()
    with McapReader(out) as r:
        for raw in r.messages(topics=["/radar", "/velodyne_left", "/mono_left", "/stereo_centre"]):
            sensor = raw.topic.strip("/")
            if sensor in seen:
                continue
            seen.add(sensor)
            frame = to_frame(sensor, decode(raw))
            assert frame.timestamp_ns == raw.log_time_ns
            ts = raw.log_time_ns // 1000
            if sensor == "radar":
                img = cv2.imread(str(seq / "radar" / f"{ts}.png"), cv2.IMREAD_UNCHANGED)
                np.testing.assert_allclose(frame.fft, img[:, 11:] / 255.0, atol=1e-6)
            elif sensor == "velodyne_left":
                assert frame.points.dtype == np.float32 and frame.points.shape[1] == 4
                assert frame.points.shape[0] > 1000
            else:
                folder = "stereo/centre" if sensor == "stereo_centre" else sensor
                img = cv2.imread(str(seq / folder / f"{ts}.png"), cv2.IMREAD_UNCHANGED)
                np.testing.assert_array_equal(frame.image, img)
                assert frame.encoding == ("bayer_gbrg8" if sensor.startswith("stereo") else "bayer_rggb8")
    assert seen == {"radar", "velodyne_left", "mono_left", "stereo_centre"}


def test_interpolation_uses_true_division_and_drops_outside_anchors():
    traj = Trajectory(
        np.array([0, 1000]),
        np.array([[0.0, 0, 0], [10.0, 0, 0]]),
        np.array([[0, 0, 0, 1.0], [0, 0, np.sin(0.5), np.cos(0.5)]]),
        "ins",
    )
    fp = frame_poses(traj, np.array([-5, 250, 999, 1001]))
    assert list(fp.covered) == [False, True, True, False]
    np.testing.assert_allclose(fp.positions[:, 0], [2.5, 9.99])  # the SDK's // would give 0 and 0
    np.testing.assert_allclose(fp.quats_xyzw[0], [0, 0, np.sin(0.125), np.cos(0.125)], atol=1e-12)
    cam = frame_poses(traj, np.array([100, 260, 700]))
    samples = build_samples(
        traj,
        {"radar": fp, "mono_left": cam},
        {"radar": "/radar", "mono_left": "/mono_left"},
        "radar",
        max_gap_ns=None,
    )
    assert [s["timestamp_ns"] for s in samples] == [250, 999]
    assert samples[0]["frames"]["mono_left"]["timestamp_ns"] == 260
    assert samples[1]["frames"]["mono_left"]["timestamp_ns"] == 700
    assert samples[0]["frames"]["mono_left"]["distance_m"] == pytest.approx(0.1)
    gapped = build_samples(
        traj,
        {"radar": fp, "mono_left": cam},
        {"radar": "/radar", "mono_left": "/mono_left"},
        "radar",
        max_gap_ns=200,
    )
    assert "mono_left" not in gapped[1]["frames"]


def test_groups_match_brute_force_nearest_with_the_time_gap():
    """The batched KD-tree query picks what a brute-force search of the same rule picks.

    Six laps of one circle put frames of other laps among the nearest by position, and a 3 s hole in
    the camera leaves some anchors with no frame in the time window, so every branch of the rule runs.
    """
    rng = np.random.default_rng(7)
    t = np.linspace(0, 60e9, 3001).astype(np.int64)
    angle = 2 * np.pi * 6 * t / 60e9
    circle = np.stack([20 * np.cos(angle), 20 * np.sin(angle), rng.normal(0, 0.05, t.size)], axis=1)
    traj = Trajectory(t, circle, np.tile([0, 0, 0, 1.0], (t.size, 1)), "ins")
    radar = frame_poses(traj, np.linspace(t[0], t[-1], 240).astype(np.int64))
    cam_t = np.sort(rng.integers(t[0], t[-1], 400))
    cam = frame_poses(traj, cam_t[(cam_t < 30e9) | (cam_t > 33e9)])
    gap = 250_000_000
    samples = build_samples(
        traj, {"radar": radar, "cam": cam}, {"radar": "/radar", "cam": "/cam"}, "radar", max_gap_ns=gap
    )
    assert len(samples) == 240
    branches = {"nearest": 0, "later": 0, "window": 0, "none": 0}
    for s, p, ta in zip(samples, radar.positions, radar.times_ns, strict=True):
        d = np.linalg.norm(cam.positions - p, axis=1)
        order = np.argsort(d, kind="stable")[:8]
        near = [j for j in order if abs(int(cam.times_ns[j]) - int(ta)) <= gap]
        window = np.flatnonzero(np.abs(cam.times_ns - ta) <= gap)
        if near:
            want = near[0]
            branches["nearest" if want == order[0] else "later"] += 1
        elif window.size:
            want = window[np.argmin(d[window])]
            branches["window"] += 1
        else:
            want = None
            branches["none"] += 1
        got = s["frames"].get("cam")
        if want is None:
            assert got is None
        else:
            assert got["timestamp_ns"] == int(cam.times_ns[want])
            assert got["distance_m"] == pytest.approx(d[want], abs=1e-9)
    assert min(branches.values()) > 0, branches


def test_parallel_failure_leaves_nothing(seq, tmp_path, capsys):
    bad = tmp_path / "seq"
    shutil.copytree(seq, bad)
    victim = sorted((bad / "mono_left").glob("*.png"))[-1]
    victim.write_bytes(victim.read_bytes()[:100])
    out = tmp_path / "bad.mcap"
    assert main(["convert", "oxford", str(bad), "-o", str(out), "--jobs", "2", "--quiet"]) == 2
    assert str(victim) in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "bad.mcap.partial").exists()


def test_to_frame_lidar_drops_non_finite_points_and_rejects_unknown_sensors():
    from unloc_stream.errors import UnlocError
    from unloc_stream.mcap.decode import PointCloudMsg
    from unloc_stream.sensor_frames import to_frame

    pts = np.zeros(
        3, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "u1"), ("timestamp", "<f8")]
    )
    pts["x"] = [1.0, np.nan, 3.0]
    pts["intensity"] = [10, 20, 30]
    frame = to_frame("lidar", PointCloudMsg(timestamp_ns=5, frame_id="lidar", points=pts))
    np.testing.assert_array_equal(frame.points, [[1, 0, 0, 10], [3, 0, 0, 30]])
    assert frame.points.dtype == np.float32 and frame.timestamp_ns == 5
    with pytest.raises(UnlocError, match="unknown sensor"):
        to_frame("sonar", PointCloudMsg(timestamp_ns=5, frame_id="x", points=pts))


def test_output_folder_missing(seq, tmp_path, capsys):
    out = tmp_path / "no" / "such" / "dir.mcap"
    assert main(["convert", "oxford", str(seq), "-o", str(out), "--jobs", "1", "--quiet"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_frames_files_are_announced_ahead_of_their_decoding(tmp_path, monkeypatch):
    """Decoding in the writing process asks the kernel for each file READ_AHEAD_FRAMES frames early."""
    from types import SimpleNamespace

    from unloc_stream.datasets import decoding

    announced: list[str] = []
    monkeypatch.setattr(decoding, "read_ahead", announced.append)
    frames = [SimpleNamespace(path=f"f{i}") for i in range(20)]
    seen = []
    for f in decoding._announced(frames, 3):
        seen.append(f.path)
        assert len(announced) == min(len(seen) + 3, 20)  # three files ahead of the one handed out
    assert seen == announced == [f.path for f in frames]
    monkeypatch.undo()
    decoding.read_ahead(str(tmp_path / "missing.png"))  # silent: the decoder's read names the file
    (tmp_path / "a.bin").write_bytes(b"abc")
    decoding.read_ahead(str(tmp_path / "a.bin"))
    assert (tmp_path / "a.bin").read_bytes() == b"abc"
