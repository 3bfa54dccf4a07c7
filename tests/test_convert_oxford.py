"""`unloc convert oxford`: every frame once, exact time and bytes or points, calibration, ground truth."""

from __future__ import annotations

import json
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tools.fixtures.mcap_dump import attachments, cloud_points, metadata, read_all  # noqa: E402
from tools.fixtures.oxford import OXFORD_EXTRINSICS  # noqa: E402
from tools.fixtures.oxford_sequence import vehicle_pose, write_oxford_sequence  # noqa: E402
from unloc_stream.cli.main import main  # noqa: E402
from unloc_stream.frames import native_poses_from_map  # noqa: E402

LOCAL_MAP = "map: the drive's start, x forward, y left, z up (no geographic origin)"

CAMERA_DIRS = {
    "stereo_left": "stereo/left",
    "stereo_centre": "stereo/centre",
    "stereo_right": "stereo/right",
    "mono_left": "mono_left",
    "mono_right": "mono_right",
    "mono_rear": "mono_rear",
}
ELEV = np.array(
    [
        -0.1862,
        -0.1628,
        -0.1396,
        -0.1164,
        -0.0930,
        -0.0698,
        -0.0466,
        -0.0232,
        0,
        0.0232,
        0.0466,
        0.0698,
        0.0930,
        0.1164,
        0.1396,
        0.1628,
        0.1862,
        0.2094,
        0.2327,
        0.2560,
        0.2793,
        0.3025,
        0.3259,
        0.3491,
        0.3723,
        0.3957,
        0.4189,
        0.4421,
        0.4655,
        0.4887,
        0.5119,
        0.5353,
    ]
)


def _se3(v) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("xyz", v[3:]).as_matrix()
    t[:3, 3] = v[:3]
    return t


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    """A 1 s sequence with every sensor, converted once (decoded in this process)."""
    tmp = tmp_path_factory.mktemp("oxford")
    info = write_oxford_sequence(tmp / "seq", duration_s=1.0, with_models=True)
    out = tmp / "out.mcap"
    rc = main(
        [
            "convert",
            "oxford",
            str(tmp / "seq"),
            "-o",
            str(out),
            "--jobs",
            "1",
            "--quiet",
            "--models",
            str(tmp / "seq" / "models"),
            "--radar-cartesian",
        ]
    )
    assert rc == 0
    return info, out, read_all(out)


def test_every_frame_once_with_exact_time(converted):
    info, _, msgs = converted
    for sensor, stamps in info.timestamps.items():
        names = [f"stereo_{s}" for s in ("left", "centre", "right")] if sensor == "stereo" else [sensor]
        for name in names:
            got = [m.log_time for m in msgs[f"/{name}"]]
            assert got == [ts * 1000 for ts in stamps], name
            stamps_msg = [
                m.value.timestamp.seconds * 10**9 + m.value.timestamp.nanos for m in msgs[f"/{name}"]
            ]
            assert stamps_msg == got
    assert len(msgs["/radar/cartesian"]) == len(info.timestamps["radar"])


def test_radar_and_camera_bytes_unchanged(converted):
    info, _, msgs = converted
    root = info.root
    for ts, m in zip(info.timestamps["radar"], msgs["/radar"], strict=True):
        assert m.schema == "foxglove.CompressedImage"
        assert m.value.format == "png" and m.value.frame_id == "radar"
        assert m.value.data == (root / "radar" / f"{ts}.png").read_bytes()
    for sensor, folder in CAMERA_DIRS.items():
        stamps = info.timestamps["stereo" if sensor.startswith("stereo") else sensor]
        encoding = "bayer_gbrg8" if sensor.startswith("stereo") else "bayer_rggb8"
        for ts, m in zip(stamps, msgs[f"/{sensor}"], strict=True):
            mosaic = cv2.imread(str(root / folder / f"{ts}.png"), cv2.IMREAD_UNCHANGED)
            assert m.value.encoding == encoding
            assert (m.value.width, m.value.height, m.value.step) == (64, 64, 64)
            assert m.value.data == mosaic.tobytes()


def _png_filters(path: Path) -> set[int]:
    """The filter type of every row of an 8-bit grayscale PNG (read with zlib, not an image library)."""
    data, pos, idat, width = path.read_bytes(), 8, b"", 0
    while pos < len(data):
        n, kind = int.from_bytes(data[pos : pos + 4], "big"), data[pos + 4 : pos + 8]
        if kind == b"IHDR":
            width = int.from_bytes(data[pos + 8 : pos + 12], "big")
        elif kind == b"IDAT":
            idat += data[pos + 8 : pos + 8 + n]
        pos += 12 + n
    raw = zlib.decompress(idat)
    return set(raw[:: width + 1])


def test_filtered_camera_pngs_decode_exactly(tmp_path):
    """Photograph-like mosaics compress (real Huffman-coded data, filtered rows); the RawImage still
    holds the mosaic exactly, checked against Pillow's independent decoder."""
    from PIL import Image

    info = write_oxford_sequence(
        tmp_path / "seq", duration_s=0.3, sensors=("stereo", "mono_left"), image_size=(96, 128),
        camera_texture="scene",
    )
    out = tmp_path / "o.mcap"
    assert main(["convert", "oxford", str(info.root), "-o", str(out), "--jobs", "1", "--quiet"]) == 0
    msgs = read_all(out)
    filters: set[int] = set()
    for sensor in ("stereo_left", "stereo_centre", "stereo_right", "mono_left"):
        stamps = info.timestamps["stereo" if sensor.startswith("stereo") else sensor]
        assert len(msgs[f"/{sensor}"]) == len(stamps) > 0
        for ts, m in zip(stamps, msgs[f"/{sensor}"], strict=True):
            png = info.root / CAMERA_DIRS[sensor] / f"{ts}.png"
            filters |= _png_filters(png)
            assert (m.value.width, m.value.height) == (128, 96)
            assert m.value.data == np.asarray(Image.open(png)).tobytes()
    assert filters - {0}, filters
    centre = sorted((info.root / "stereo" / "centre").glob("*.png"))
    assert sum(p.stat().st_size for p in centre) < 0.9 * 96 * 128 * len(centre)  # it compresses


def test_velodyne_png_points_as_the_sdk(converted):
    info, _, msgs = converted
    for ts, m in zip(info.timestamps["velodyne_left"], msgs["/velodyne_left"], strict=True):
        img = cv2.imread(str(info.root / "velodyne_left" / f"{ts}.png"), cv2.IMREAD_UNCHANGED)
        n = img.shape[1]
        r = (
            np.array(
                [
                    [int(img[32 + 2 * k, c]) | int(img[33 + 2 * k, c]) << 8 for c in range(n)]
                    for k in range(32)
                ]
            )
            * 0.002
        )
        az = (img[96].astype(np.int64) | img[97].astype(np.int64) << 8) * 2 * np.pi / 36000
        t_us = sum(img[98 + b].astype(np.int64) << (8 * b) for b in range(8))
        keep = r > 1.0
        e = ELEV[:, None]
        pts = cloud_points(m.value)
        assert [f.name for f in m.value.fields] == ["x", "y", "z", "intensity", "ring", "time"]
        assert len(pts) == keep.sum() and 0 < len(pts) < 32 * n
        np.testing.assert_allclose(pts["x"], (np.sin(az) * r * np.cos(e))[keep], atol=1e-4)
        np.testing.assert_allclose(pts["y"], (-np.cos(az) * r * np.cos(e))[keep], atol=1e-4)
        np.testing.assert_allclose(pts["z"], (r * np.sin(e) - 0.090805)[keep], atol=1e-4)
        np.testing.assert_array_equal(pts["intensity"], img[:32][keep].astype(np.float32))
        np.testing.assert_array_equal(pts["ring"], np.broadcast_to(np.arange(32)[:, None], r.shape)[keep])
        np.testing.assert_allclose(
            pts["time"], np.broadcast_to((t_us - ts)[None, :] * 1e-6, r.shape)[keep], atol=1e-7
        )


def test_sick_points_exact(converted):
    info, _, msgs = converted
    for ts, m in zip(info.timestamps["lms_front"], msgs["/lms_front"], strict=True):
        raw = np.fromfile(info.root / "lms_front" / f"{ts}.bin", dtype="<f8").reshape(-1, 3)
        pts = cloud_points(m.value)
        np.testing.assert_array_equal(pts["x"], raw[:, 0])
        np.testing.assert_array_equal(pts["intensity"], raw[:, 2])
        assert not pts["z"].any()
    ts = info.timestamps["ldmrs"][0]
    raw = np.fromfile(info.root / "ldmrs" / f"{ts}.bin", dtype="<f8").reshape(-1, 3)
    np.testing.assert_array_equal(cloud_points(msgs["/ldmrs"][0].value)["z"], raw[:, 2])


def test_ins_gps_and_odometry_channels(converted):
    info, out, msgs = converted
    rows = (info.root / "gps" / "ins.csv").read_text().splitlines()[1:]
    kept = [r.split(",") for r in rows]  # without --start/--duration every row, also those before a frame
    first_frame = min(s[0] for s in info.timestamps.values())
    assert int(kept[0][0]) < first_frame
    assert [m.log_time for m in msgs["/gps/fix"]] == [int(r[0]) * 1000 for r in kept]
    assert [m.value.latitude for m in msgs["/gps/fix"]] == [float(r[2]) for r in kept]
    xyz, _ = vehicle_pose(np.array([int(r[0]) for r in kept]))
    assert {m.value.frame_id for m in msgs["/gps/ins"]} == {"map"}
    got = np.array(
        [
            [m.value.pose.position.x, m.value.pose.position.y, m.value.pose.position.z]
            for m in msgs["/gps/ins"]
        ]
    )
    quats = np.array([[m.value.pose.orientation.x, m.value.pose.orientation.y, m.value.pose.orientation.z,
                       m.value.pose.orientation.w] for m in msgs["/gps/ins"]])
    native, _ = native_poses_from_map(metadata(out)["frames"], got, quats)
    np.testing.assert_allclose(native, xyz, atol=1e-6)
    assert msgs["/gps/gps"] and msgs["/gps/gps"][0].value.position_covariance[0] == pytest.approx(0.25)
    gps = (info.root / "gps" / "gps.csv").read_text().splitlines()[1:]
    assert [m.log_time for m in msgs["/gps/gps"]] == [int(r.split(",")[0]) * 1000 for r in gps]
    vo = (info.root / "vo" / "vo.csv").read_text().splitlines()[1:]
    assert len(msgs["/vo"]) == len(vo)
    first = vo[0].split(",")
    m = msgs["/vo"][0]
    # Chained in `odom` (base_link at the first row): the first row's motion, y and z mirrored into FLU.
    assert m.log_time == int(first[0]) * 1000 and m.value.frame_id == "odom"
    assert (m.value.pose.position.x, m.value.pose.position.y, m.value.pose.position.z) == pytest.approx(
        (float(first[2]), -float(first[3]), -float(first[4])))
    tfs = {t.value.child_frame_id: t.value for t in msgs["/tf_static"]}
    assert tfs["odom"].parent_frame_id == "map" and tfs["radar_odom"].parent_frame_id == "map"
    assert len(msgs["/radar_odometry"]) == len(info.timestamps["radar"]) - 1


def test_tf_static_has_published_extrinsics_and_inverted_monos(converted):
    _, _, msgs = converted
    tfs = {m.value.child_frame_id: m.value for m in msgs["/tf_static"]}
    assert {
        "radar",
        "velodyne_left",
        "velodyne_right",
        "mono_left",
        "stereo_centre",
        "ins",
        "lms_front",
    } <= set(tfs)
    sensors = {k: t for k, t in tfs.items() if not k.endswith("_optical") and "odom" not in k}
    assert all(t.parent_frame_id == "base_link" for t in sensors.values())
    # base_link is the vehicle frame turned FLU: y and z change sign.
    v = tfs["velodyne_left"]
    x, y, z = OXFORD_EXTRINSICS["velodyne_left"][:3]
    assert (v.translation.x, v.translation.y, v.translation.z) == pytest.approx((x, -y, -z))
    inv = np.linalg.inv(_se3(OXFORD_EXTRINSICS["mono_left"]))
    m = tfs["mono_left"]
    assert (m.translation.x, m.translation.y, m.translation.z) == pytest.approx(
        (inv[0, 3], -inv[1, 3], -inv[2, 3]))
    assert m.translation.y > 0  # the left camera sits on the left (+y in base_link) once inverted
    optical = tfs["mono_left_optical"]
    assert optical.parent_frame_id == "mono_left"
    r = Rotation.from_quat([optical.rotation.x, optical.rotation.y, optical.rotation.z, optical.rotation.w])
    np.testing.assert_allclose(r.apply([0, 0, 1]), [1, 0, 0], atol=1e-12)  # optical z: the camera's x
    np.testing.assert_allclose(r.apply([0, 1, 0]), [0, 0, 1], atol=1e-12)  # optical y down: the camera's z


def test_camera_models_and_facts_stored(converted):
    _, out, _ = converted
    att = attachments(out)
    assert "models/stereo_narrow_left.txt" in att and "unloc/convert.json" in att
    facts = json.loads(att["unloc/convert.json"])
    assert facts["dataset"] == "oxford" and facts["source"] == "seq" and facts["ground_truth"] == "ins"
    options = facts["options"]  # what else shaped the file; paths as their names, nothing run-only
    assert options["compression"] == "none" and options["chunk_size"] == 4 * 1024 * 1024
    assert options["models"] == "models" and options["velodyne"] == "auto"
    assert not {"jobs", "quiet", "force", "output", "src"} & set(options)
    meta = metadata(out)
    assert meta["camera_model/stereo_centre"]["fx"] == "964.828979"
    assert meta["dataset"]["utm_zone"] == "30U"
    assert meta["dataset"]["world_frame"] == "map: ENU: x east, y north, z up"
    assert meta["frames"]["native_world"] == "UTM (northing, easting, down) (x north, y east, z down)"
    assert meta["frames"]["utm_zone"] == "30U"
    assert meta["frames"]["geographic_origin"].startswith("UTM zone 30U")


def _expected_vehicle(root: Path, t_us: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Independent reference: INS interpolated (linear, slerp, true division), then · inv(G_vehicle_ins)."""
    rows = np.array(
        [
            [float(v) for i, v in enumerate(r.split(",")) if i not in (1, 8)]
            for r in (root / "gps" / "ins.csv").read_text().splitlines()[1:]
        ]
    )
    t = rows[:, 0]
    pos = np.stack([np.interp(t_us, t, rows[:, 4 + k]) for k in range(3)], axis=1)
    rot = Slerp(t, Rotation.from_euler("xyz", rows[:, 10:13]))(t_us)
    g_inv = np.linalg.inv(_se3(OXFORD_EXTRINSICS["ins"]))
    p = pos + rot.apply(g_inv[:3, 3])
    r = rot * Rotation.from_matrix(g_inv[:3, :3])
    return p, r.as_quat()


def test_ground_truth_at_each_frame_stamp(converted):
    info, out, msgs = converted
    meta = metadata(out)["frames"]
    for sensor in ("radar", "velodyne_left", "mono_rear", "stereo_centre"):
        gt = msgs[f"/ground_truth/{sensor}"]
        stamps = info.timestamps["stereo" if sensor.startswith("stereo") else sensor]
        assert [m.log_time for m in gt] == [ts * 1000 for ts in stamps]
        t_us = np.array(stamps, dtype=np.float64)
        p_ref, q_ref = _expected_vehicle(info.root, t_us)
        p = np.array(
            [[m.value.pose.position.x, m.value.pose.position.y, m.value.pose.position.z] for m in gt]
        )
        q = np.array(
            [
                [
                    m.value.pose.orientation.x,
                    m.value.pose.orientation.y,
                    m.value.pose.orientation.z,
                    m.value.pose.orientation.w,
                ]
                for m in gt
            ]
        )
        assert {m.value.frame_id for m in gt} == {"map"}
        p, q = native_poses_from_map(meta, p, q)
        np.testing.assert_allclose(p, p_ref, atol=1e-6)
        np.testing.assert_allclose(np.abs(np.sum(q * q_ref, axis=1)), 1.0, atol=1e-9)
        # The synthetic drive is known exactly: the composed INS pose is the vehicle's own pose.
        xyz, rpy = vehicle_pose(np.array(stamps))
        np.testing.assert_allclose(p, xyz, atol=2e-3)
        np.testing.assert_allclose(Rotation.from_quat(q).as_euler("xyz"), rpy, atol=1e-4)


def test_samples_group_on_radar_by_nearest_position(converted):
    info, _, msgs = converted
    samples = [m.value for m in msgs["/unloc/samples"]]
    assert [s["index"] for s in samples] == list(range(len(info.timestamps["radar"])))
    gt = {
        sensor: {m.log_time: m.value.pose for m in msgs[f"/ground_truth/{sensor}"]}
        for sensor in (
            "radar",
            "velodyne_left",
            "velodyne_right",
            "mono_left",
            "mono_right",
            "mono_rear",
            "stereo_left",
            "stereo_centre",
            "stereo_right",
        )
    }
    for s, m in zip(samples, msgs["/unloc/samples"], strict=True):
        assert s["anchor"] == "radar" and s["source"] == "ins" and m.log_time == s["timestamp_ns"]
        assert set(s["frames"]) == set(gt)
        a = gt["radar"][s["timestamp_ns"]]
        assert s["pose"]["position"]["x"] == pytest.approx(a.position.x, abs=1e-9)
        pa = np.array([a.position.x, a.position.y, a.position.z])
        for sensor, ref in s["frames"].items():
            cands = {
                t: np.linalg.norm(np.array([p.position.x, p.position.y, p.position.z]) - pa)
                for t, p in gt[sensor].items()
            }
            best = min(cands, key=cands.get)
            assert ref["timestamp_ns"] == best, sensor
            assert ref["distance_m"] == pytest.approx(cands[best], abs=1e-9)
            assert ref["topic"] == f"/{sensor}"


def test_bin_velodyne_sensors_subset_and_window(tmp_path):
    info = write_oxford_sequence(
        tmp_path / "seq",
        duration_s=1.0,
        sensors=("velodyne_left", "radar"),
        velodyne_format="bin",
        with_vo=False,
    )
    out = tmp_path / "part.mcap"
    assert (
        main(
            [
                "convert",
                "oxford",
                str(tmp_path / "seq"),
                "-o",
                str(out),
                "--jobs",
                "1",
                "--quiet",
                "--sensors",
                "L1",
                "--start",
                "0.2",
                "--duration",
                "0.5",
            ]
        )
        == 0
    )
    msgs = read_all(out)
    assert "/radar" not in msgs
    t0 = min(info.timestamps["velodyne_left"][0], info.timestamps["radar"][0]) * 1000
    want = [ts for ts in info.timestamps["velodyne_left"] if t0 + 2e8 <= ts * 1000 < t0 + 7e8]
    assert [m.log_time for m in msgs["/velodyne_left"]] == [ts * 1000 for ts in want] and want
    for ts, m in zip(want, msgs["/velodyne_left"], strict=True):
        planar = np.fromfile(tmp_path / "seq" / "velodyne_left" / f"{ts}.bin", dtype="<f4").reshape(4, -1)
        pts = cloud_points(m.value)
        assert [f.name for f in m.value.fields] == ["x", "y", "z", "intensity"]
        for k, name in enumerate(("x", "y", "z", "intensity")):
            np.testing.assert_array_equal(pts[name], planar[k])
    # Without radar the groups anchor on the LiDAR.
    assert {m.value["anchor"] for m in msgs["/unloc/samples"]} == {"velodyne_left"}


def test_odometry_stands_in_without_ins(tmp_path):
    write_oxford_sequence(tmp_path / "seq", duration_s=1.0, sensors=("radar", "mono_left"), with_ins=False)
    out = tmp_path / "ro.mcap"
    assert main(["convert", "oxford", str(tmp_path / "seq"), "-o", str(out), "--jobs", "0", "--quiet"]) == 0
    msgs = read_all(out)
    samples = [m.value for m in msgs["/unloc/samples"]]
    assert samples and {s["source"] for s in samples} == {"radar_odometry"}
    meta = metadata(out)
    assert meta["dataset"]["world_frame"] == LOCAL_MAP
    assert meta["frames"]["native_world"] == (
        "the vehicle frame at the first radar odometry pose (x forward, y right, z down) "
        "(x forward, y right, z down)")
    assert "utm_zone" not in meta["dataset"]
    assert meta["frames"]["geographic_origin"] == "none: a local world"
    # Relative to the first radar scan, the radar-odometry vehicle track matches the true one.
    radar = [m.log_time // 1000 for m in msgs["/radar"]]
    xyz, rpy = vehicle_pose(np.array(radar))
    t0 = _se3(np.concatenate([xyz[0], rpy[0]]))
    for k, m in enumerate(msgs["/ground_truth/radar"]):
        rel = np.linalg.inv(t0) @ _se3(np.concatenate([xyz[k], rpy[k]]))
        p, o = m.value.pose.position, m.value.pose.orientation
        native, _ = native_poses_from_map(meta["frames"], np.array([p.x, p.y, p.z]),
                                          np.array([o.x, o.y, o.z, o.w]))
        np.testing.assert_allclose(native.ravel(), rel[:3, 3], atol=1e-6)


def test_world_frame_names_the_ground_truth_used(tmp_path):
    """Metadata `world_frame` follows the pose source: VO (without INS and radar odometry) starts at the
    identity like radar odometry, and without any pose table there is no world frame."""
    for name, tables, source, world in (
        ("vo", {"with_radar_odometry": False}, "vo", LOCAL_MAP),
        ("none", {"with_radar_odometry": False, "with_vo": False}, None,
         "none: no ground truth (no gps/ins.csv, gt/radar_odometry.csv or vo/vo.csv)"),
    ):
        write_oxford_sequence(tmp_path / name, duration_s=0.5, sensors=("stereo",), with_ins=False,
                              with_gps=False, **tables)
        out = tmp_path / f"{name}.mcap"
        args = ["convert", "oxford", str(tmp_path / name), "-o", str(out), "--jobs", "0", "--quiet"]
        assert main(args) == 0
        assert metadata(out)["dataset"]["world_frame"] == world
        assert json.loads(attachments(out)["unloc/convert.json"])["ground_truth"] == source
        gt = read_all(out).get("/ground_truth/stereo_centre", [])
        if source == "vo":  # the first frame is the first VO pose's destination: the origin
            p = gt[0].value.pose.position
            assert (p.x, p.y, p.z) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
        else:
            assert gt == []


def test_extrinsics_dir_and_original_robotcar_layout(tmp_path):
    from tools.fixtures.oxford import write_extrinsics

    info = write_oxford_sequence(tmp_path / "seq", duration_s=0.5, sensors=("stereo", "ldmrs"), with_vo=False)
    root = info.root
    # Original RobotCar download: the stereo timestamps inside stereo/.
    (root / "stereo.timestamps").rename(root / "stereo" / "stereo.timestamps")
    ext = dict(OXFORD_EXTRINSICS)
    ext["ldmrs"] = (1.0, 2.0, 3.0, 0.0, 0.0, 0.0)
    write_extrinsics(tmp_path / "ext", ext)
    out = tmp_path / "o.mcap"
    assert (
        main(
            [
                "convert",
                "oxford",
                str(root),
                "-o",
                str(out),
                "--jobs",
                "1",
                "--quiet",
                "--extrinsics",
                str(tmp_path / "ext"),
            ]
        )
        == 0
    )
    msgs = read_all(out)
    assert len(msgs["/stereo_centre"]) == len(info.timestamps["stereo"])
    tf = {m.value.child_frame_id: m.value.translation for m in msgs["/tf_static"]}
    assert (tf["ldmrs"].x, tf["ldmrs"].y, tf["ldmrs"].z) == (1.0, -2.0, -3.0)  # under base_link (FLU)
    assert metadata(out)["dataset"]["extrinsics"] == "ext"  # the folder's name: no bytes depend on the place
    # The groups anchor on a camera when there is neither radar nor LiDAR.
    assert {m.value["anchor"] for m in msgs["/unloc/samples"]} == {"stereo_centre"}
