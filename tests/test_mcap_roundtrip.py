"""Round trip of every message type through McapWriter and McapReader, with exact values and times."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tools.fixtures.realdata import REALDATA
from unloc_stream.errors import UnlocError
from unloc_stream.mcap import foxglove_msgs as fm
from unloc_stream.mcap.reader import (
    CompressedImageMsg,
    FrameTransformMsg,
    LocationFixMsg,
    McapReader,
    PointCloudMsg,
    PoseMsg,
    RawImageMsg,
    decode,
)
from unloc_stream.mcap.writer import McapWriter

T0 = 1547131046353776000

LIDAR_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2"), ("time", "<f4")]
)


def lidar_points(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pts = np.zeros(n, LIDAR_DTYPE)
    for name in ("x", "y", "z"):
        pts[name] = rng.normal(0, 20, n)
    pts["intensity"] = rng.integers(0, 256, n)
    pts["ring"] = rng.integers(0, 32, n)
    pts["time"] = rng.uniform(0, 0.05, n)
    return pts


def sample(index: int, ts: int) -> dict:
    return {
        "index": index,
        "timestamp_ns": ts,
        "anchor": "radar",
        "frame_id": "world",
        "pose": {
            "position": {"x": 5735848.358489, "y": 620057.410348, "z": -114.696263},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.3826834, "w": 0.9238795},
        },
        "source": "ins",
        "frames": {
            "radar": {"topic": "/radar", "timestamp_ns": ts, "distance_m": 0.0},
            "velodyne_left": {"topic": "/velodyne_left", "timestamp_ns": ts + 6_224_000, "distance_m": 0.12},
        },
    }


def estimate(ts: int) -> dict:
    return {
        "timestamp_ns": ts,
        "frame_id": "world",
        "pose": {
            "position": {"x": 1.5, "y": -2.25, "z": 0.125},
            "orientation": {"x": 0, "y": 0, "z": 0, "w": 1},
        },
        "combination": "L1+C1+R",
        "sensors": [{"sensor": "velodyne_left", "timestamp_ns": ts + 7}],
        "model_id": "sha256:ab12",
        "latency_ms": 12.5,
        "sample_index": 17,
    }


def worker_status(ts: int) -> dict:
    return {
        "name": "w1",
        "model_id": "sha256:ab12",
        "timestamp_ns": ts,
        "uptime_s": 3.5,
        "sensors_selected": ["velodyne_left", "radar"],
        "sensors_alive": ["radar"],
        "sensors": {
            "radar": {
                "frames_in": 12,
                "frames_used": 11,
                "dropped_stale": 1,
                "bad_payloads": 0,
                "last_frame_ns": ts - 5,
                "alive": True,
            },
            "velodyne_left": {
                "frames_in": 0,
                "frames_used": 0,
                "dropped_stale": 0,
                "bad_payloads": 0,
                "alive": False,
            },
        },
        "estimates_published": 11,
        "predictions_skipped": 2,
        "latency_ms": {"p50": 8.5, "p95": 14.0, "count": 11},
        "state": "running",
        "message": "",
    }


def test_every_message_type_round_trips_exactly(tmp_path: Path) -> None:
    path = tmp_path / "all.mcap"
    pts = lidar_points(500)
    bayer = np.random.default_rng(1).integers(0, 256, (6, 8), dtype=np.uint8)
    png = (REALDATA / "oxford-radar" / "1547131046353776.png").read_bytes()
    cov = np.arange(9, dtype=np.float64).reshape(3, 3) * 0.01
    with McapWriter(path) as w:
        w.write(
            "/tf_static",
            fm.FRAME_TRANSFORM,
            fm.frame_transform(
                T0,
                "vehicle",
                "velodyne_left",
                (-0.60072, -0.34077, -0.26837),
                (0.0, 0.0, -0.7071068, 0.7071068),
            ),
            T0,
        )
        w.write(
            "/velodyne_left",
            fm.POINT_CLOUD,
            fm.point_cloud(pts, T0 + 6_224_000, "velodyne_left"),
            T0 + 6_224_000,
        )
        w.write("/mono_left", fm.RAW_IMAGE, fm.raw_image(bayer, "bayer_rggb8", T0 + 10, "mono_left"), T0 + 10)
        w.write("/radar", fm.COMPRESSED_IMAGE, fm.compressed_image(png, "png", T0, "radar"), T0)
        w.write(
            "/gps/ins",
            fm.POSE_IN_FRAME,
            fm.pose_in_frame(
                T0 + 3,
                "world",
                (5735848.358489, 620057.410348, -114.696263),
                (0.01, -0.02, 0.3826834, 0.9238795),
            ),
            T0 + 3,
            publish_time_ns=T0 + 99,
            sequence=4,
        )
        w.write(
            "/gps/fix",
            fm.LOCATION_FIX,
            fm.location_fix(
                T0 + 4,
                "gps",
                51.760642,
                -1.260381,
                114.696263,
                cov,
                fm.LocationFix.PositionCovarianceType.DIAGONAL_KNOWN,
            ),
            T0 + 4,
        )
        w.write("/unloc/samples", "unloc.Sample", sample(17, T0), T0)
        w.write("/unloc/estimate/L1+C1+R", "unloc.PoseEstimate", estimate(T0 + 1), T0 + 1)
        w.write("/unloc/worker/w1/status", "unloc.WorkerStatus", worker_status(T0 + 2), T0 + 2)
        assert not path.exists() and w.partial.exists()
    assert path.exists() and not (tmp_path / "all.mcap.partial").exists()

    with McapReader(path) as r:
        assert r.indexed
        msgs = list(r.messages())
    assert [m.log_time_ns for m in msgs] == sorted(m.log_time_ns for m in msgs)
    by_topic = {m.topic: m for m in msgs}
    assert len(by_topic) == 9

    tf = decode(by_topic["/tf_static"])
    assert isinstance(tf, FrameTransformMsg)
    assert (tf.timestamp_ns, tf.parent_frame_id, tf.child_frame_id) == (T0, "vehicle", "velodyne_left")
    np.testing.assert_array_equal(tf.translation, [-0.60072, -0.34077, -0.26837])
    np.testing.assert_array_equal(tf.rotation, [0.0, 0.0, -0.7071068, 0.7071068])

    pc = decode(by_topic["/velodyne_left"])
    assert isinstance(pc, PointCloudMsg)
    assert (pc.timestamp_ns, pc.frame_id) == (T0 + 6_224_000, "velodyne_left")
    assert pc.points.dtype.names == LIDAR_DTYPE.names
    assert [pc.points.dtype[n].str for n in pc.points.dtype.names] == ["<f4"] * 4 + ["<u2", "<f4"]
    assert pc.points.tobytes() == pts.tobytes()
    np.testing.assert_array_equal(pc.orientation, [0, 0, 0, 1])

    img = decode(by_topic["/mono_left"])
    assert isinstance(img, RawImageMsg)
    assert (img.timestamp_ns, img.frame_id, img.encoding) == (T0 + 10, "mono_left", "bayer_rggb8")
    np.testing.assert_array_equal(img.image, bayer)

    radar = decode(by_topic["/radar"])
    assert isinstance(radar, CompressedImageMsg)
    assert (radar.timestamp_ns, radar.format, radar.frame_id) == (T0, "png", "radar")
    assert radar.data == png

    ins_raw = by_topic["/gps/ins"]
    assert (ins_raw.publish_time_ns, ins_raw.sequence, ins_raw.schema_name) == (
        T0 + 99,
        4,
        "foxglove.PoseInFrame",
    )
    ins = decode(ins_raw)
    assert isinstance(ins, PoseMsg)
    assert (ins.timestamp_ns, ins.frame_id) == (T0 + 3, "world")
    np.testing.assert_array_equal(ins.position, [5735848.358489, 620057.410348, -114.696263])
    np.testing.assert_array_equal(ins.orientation, [0.01, -0.02, 0.3826834, 0.9238795])

    fix = decode(by_topic["/gps/fix"])
    assert isinstance(fix, LocationFixMsg)
    assert (fix.timestamp_ns, fix.latitude, fix.longitude, fix.altitude) == (
        T0 + 4,
        51.760642,
        -1.260381,
        114.696263,
    )
    np.testing.assert_array_equal(fix.position_covariance, cov)
    assert fix.position_covariance_type == fm.LocationFix.PositionCovarianceType.DIAGONAL_KNOWN

    assert decode(by_topic["/unloc/samples"]) == sample(17, T0)
    assert decode(by_topic["/unloc/estimate/L1+C1+R"]) == estimate(T0 + 1)
    assert decode(by_topic["/unloc/worker/w1/status"]) == worker_status(T0 + 2)
    assert by_topic["/unloc/samples"].schema_encoding == "jsonschema"
    assert by_topic["/unloc/samples"].message_encoding == "json"


def test_point_cloud_is_zero_copy_when_packed_and_gathered_when_padded(tmp_path: Path) -> None:
    packed = lidar_points(100, seed=3)
    padded_dtype = np.dtype(
        {
            "names": ["x", "y", "z", "intensity"],
            "formats": ["<f4"] * 4,
            "offsets": [0, 4, 8, 16],
            "itemsize": 24,
        }
    )
    padded = np.zeros(50, padded_dtype)
    padded["x"] = np.arange(50)
    padded["intensity"] = np.arange(50) * 2
    path = tmp_path / "pc.mcap"
    with McapWriter(path) as w:
        w.write("/lidar", fm.POINT_CLOUD, fm.point_cloud(packed, T0, "lidar"), T0)
        w.write("/velodyne_right", fm.POINT_CLOUD, fm.point_cloud(padded, T0 + 1, "velodyne_right"), T0 + 1)
    with McapReader(path) as r:
        zero, gathered = (decode(m) for m in r.messages())
    # Packed: the array views the decoded bytes (no copy of the points).
    assert isinstance(zero.points.base, bytes) and not zero.points.flags.owndata
    assert len(zero.points.base) == packed.nbytes
    assert np.shares_memory(zero.points["x"], zero.points)
    np.testing.assert_array_equal(zero.points["ring"], packed["ring"])
    # Padded (stride 24 > 16 bytes of fields): a gather into a packed array.
    assert gathered.points.flags.owndata and gathered.points.dtype.itemsize == 16
    np.testing.assert_array_equal(gathered.points["x"], np.arange(50, dtype=np.float32))
    np.testing.assert_array_equal(gathered.points["intensity"], np.arange(50, dtype=np.float32) * 2)


def test_raw_image_honours_step_and_channels() -> None:
    img = fm.raw_image(np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3), "rgb8", T0, "cam")
    # Pad each row to 12 bytes: the decoder must use the step, not width * channels.
    img.data = img.data[:9] + b"\xee" * 3 + img.data[9:] + b"\xee" * 3
    img.step = 12

    class Msg:
        topic, schema_name, message_encoding, log_time_ns = "/cam", fm.RAW_IMAGE, "protobuf", T0
        data = img.SerializeToString()

    out = decode(Msg)
    assert out.image.shape == (2, 3, 3)
    np.testing.assert_array_equal(out.image, np.arange(18, dtype=np.uint8).reshape(2, 3, 3))
    mono16 = fm.raw_image(np.array([[1, 65535]], dtype=np.uint16), "mono16", T0, "cam")
    Msg.data = mono16.SerializeToString()
    np.testing.assert_array_equal(decode(Msg).image, [[1, 65535]])
    with pytest.raises(UnlocError, match="bayer_rggb8 needs 1 channel"):
        fm.raw_image(np.zeros((2, 2, 3), np.uint8), "bayer_rggb8", T0, "cam")


def test_serialized_parts_concatenate_to_the_whole_message() -> None:
    """The decoders hand a frame's large field apart from the rest of its message: same bytes."""
    pts = lidar_points(3000, seed=5)
    img = np.random.default_rng(1).integers(0, 256, (40, 64), dtype=np.uint8)
    png = bytes(range(256)) * 300  # 76,800 bytes: a three-byte length
    cases = [
        (fm.point_cloud_split(pts, T0, "velodyne_left", (1.5, -2.0, 0.25), (0.0, 0.0, 0.6, 0.8)),
         fm.point_cloud(pts, T0, "velodyne_left", (1.5, -2.0, 0.25), (0.0, 0.0, 0.6, 0.8))),
        (fm.raw_image_split(img, "bayer_gbrg8", T0 + 7, "stereo_centre"),
         fm.raw_image(img, "bayer_gbrg8", T0 + 7, "stereo_centre")),  # frame_id (7) comes after data (6)
        ((fm.compressed_image(b"", "png", T0, "radar"), png), fm.compressed_image(png, "png", T0, "radar")),
        ((fm.compressed_image(b"", "png", T0, "radar"), b""), fm.compressed_image(b"", "png", T0, "radar")),
        ((fm.raw_image_split(img[:, :0], "mono8", T0, "cam")), fm.raw_image(img[:, :0], "mono8", T0, "cam")),
    ]
    for (msg, data), whole in cases:
        head, view, tail = fm.serialized_parts(msg, data)
        assert head + bytes(view) + tail == whole.SerializeToString(), whole.DESCRIPTOR.full_name
    _, view, tail = fm.serialized_parts(*cases[0][0])
    assert np.shares_memory(np.frombuffer(view, np.uint8), cases[0][0][1]) and tail == b""
    with pytest.raises(UnlocError, match="data is already set"):
        fm.serialized_parts(cases[2][1], png)


def test_a_file_read_into_its_message_is_the_whole_message(tmp_path: Path, monkeypatch) -> None:
    """KITTI's scans are read straight into the serialized PointCloud: same bytes as building it."""
    from unloc_stream.datasets.decoding import read_into_message
    from unloc_stream.datasets.velodyne import XYZI_DTYPE

    pts = np.zeros(5000, XYZI_DTYPE)
    for i, name in enumerate(XYZI_DTYPE.names):
        pts[name] = np.random.default_rng(i).normal(size=pts.size)
    path = tmp_path / "scan.bin"
    path.write_bytes(pts.tobytes())
    seen = []

    def message_for(size: int):
        seen.append(size)
        if size % 16:
            raise UnlocError(f"size {size}")
        return fm.point_cloud_split(np.empty(0, XYZI_DTYPE), T0, "velodyne")[0]

    data, size = read_into_message(str(path), message_for)
    assert data.dtype == np.uint8 and size == seen[0] == pts.nbytes
    assert data.tobytes() == fm.point_cloud(pts, T0, "velodyne").SerializeToString()
    path.write_bytes(b"")
    data, size = read_into_message(str(path), message_for)
    assert size == 0 and data.tobytes() == fm.point_cloud(pts[:0], T0, "velodyne").SerializeToString()
    path.write_bytes(pts.tobytes()[:-4])
    with pytest.raises(UnlocError, match=f"size {pts.nbytes - 4}"):
        read_into_message(str(path), message_for)
    with pytest.raises(UnlocError, match=r"nope\.bin: cannot read"):
        read_into_message(str(tmp_path / "nope.bin"), message_for)
    # A file that shrinks between its size and its read (fstat reports 32 bytes more than there are).
    import os

    path.write_bytes(pts.tobytes())
    real_fstat = os.fstat
    grown = pts.nbytes + 32
    monkeypatch.setattr(os, "fstat", lambda fd: os.stat_result((*real_fstat(fd)[:6], grown, 0, 0, 0)))
    with pytest.raises(UnlocError, match=rf"scan\.bin: byte {pts.nbytes}: file ended early"):
        read_into_message(str(path), message_for)


def test_reader_filters_topics_and_time_and_merges_chunks_in_log_time_order(tmp_path: Path) -> None:
    path = tmp_path / "order.mcap"
    # Tiny chunks, topics written one after the other: the reader must merge overlapping chunks.
    with McapWriter(path, chunk_size=300) as w:
        for topic in ("/a", "/b"):
            for i in range(40):
                ts = T0 + i * 10 + (5 if topic == "/b" else 0)
                w.write(topic, fm.POSE_IN_FRAME, fm.pose_in_frame(ts, "world", (i, 0, 0), (0, 0, 0, 1)), ts)
    with McapReader(path) as r:
        assert len(r._chunk_indexes) > 4
        times = [m.log_time_ns for m in r.messages()]
        assert times == sorted(times) and len(times) == 80
        b_only = [m for m in r.messages(topics=["/b"], start_ns=T0 + 105, end_ns=T0 + 205)]
        assert [m.log_time_ns for m in b_only] == [T0 + i * 10 + 5 for i in range(10, 20)]
        assert {m.topic for m in b_only} == {"/b"}
        assert list(r.messages(topics=["/nothing"])) == []
        info = {c.topic: c for c in r.channels()}
        assert info["/a"].count == 40 and info["/a"].first_ns == T0 and info["/a"].last_ns == T0 + 390
        assert info["/b"].rate_hz == pytest.approx(1e8)
        assert info["/a"].bytes is None  # from the message indexes, no chunk decompressed
        scanned = {c.topic: c for c in r.scan().channels}
        assert scanned["/a"].bytes == sum(len(m.data) for m in r.messages(topics=["/a"]))
        assert [(c.count, c.first_ns, c.last_ns) for c in scanned.values()] == [
            (c.count, c.first_ns, c.last_ns) for c in info.values()
        ]
        assert r.channels() == r.scan().channels  # after a scan, the exact figures
        topics = r.topics()
        assert topics["/a"].schema_name == "foxglove.PoseInFrame" and topics["/a"].count == 40
        assert topics["/a"].schema_data == fm.schema_data("foxglove.PoseInFrame")


def test_metadata_and_attachments_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "meta.mcap"
    blob = bytes(range(256)) * 10
    with McapWriter(path) as w:
        w.add_metadata("dataset", {"name": "oxford", "drive": "2019-01-10-14-36-48"})
        w.add_attachment("extrinsics.json", blob, "application/json", T0)
        w.write("/gps/ins", fm.POSE_IN_FRAME, fm.pose_in_frame(T0, "world", (1, 2, 3), (0, 0, 0, 1)), T0)
    with McapReader(path) as r:
        assert [(m.name, m.data) for m in r.metadata()] == [
            ("dataset", {"name": "oxford", "drive": "2019-01-10-14-36-48"})
        ]
        (att,) = r.attachments()
        assert (att.name, att.media_type, att.size, att.log_time_ns) == (
            "extrinsics.json",
            "application/json",
            len(blob),
            T0,
        )
        assert r.attachment("extrinsics.json") == blob
        with pytest.raises(UnlocError, match="no attachment named 'nope'"):
            r.attachment("nope")
    with pytest.raises(UnlocError, match="values must be strings"), McapWriter(tmp_path / "bad.mcap") as w:
        w.add_metadata("x", {"a": 1})  # type: ignore[dict-item]
    assert not (tmp_path / "bad.mcap").exists() and not (tmp_path / "bad.mcap.partial").exists()


def test_write_raw_keeps_bytes_times_and_schema(tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    with McapWriter(src) as w:
        for i in range(5):
            w.write(
                "/radar",
                fm.COMPRESSED_IMAGE,
                fm.compressed_image(bytes([i]) * 10, "png", T0 + i, "radar"),
                T0 + i,
                publish_time_ns=T0 + 100 + i,
                sequence=i,
            )
        w.write("/unloc/samples", "unloc.Sample", sample(0, T0), T0)
    copy = tmp_path / "copy.mcap"
    with McapReader(src) as r, McapWriter(copy) as w:
        topics = r.topics()
        originals = list(r.messages())
        for m in originals:
            t = topics[m.topic]
            w.write_raw(
                m.topic,
                t.schema_name,
                t.message_encoding,
                t.schema_encoding,
                t.schema_data,
                m.data,
                m.log_time_ns,
                m.publish_time_ns,
                m.sequence,
            )
    with McapReader(copy) as r:
        copied = list(r.messages())
        assert r.topics()["/radar"].schema_data == fm.schema_data(fm.COMPRESSED_IMAGE)
    key = [
        (m.topic, m.data, m.log_time_ns, m.publish_time_ns, m.sequence, m.schema_name, m.schema_data)
        for m in originals
    ]
    assert key == [
        (m.topic, m.data, m.log_time_ns, m.publish_time_ns, m.sequence, m.schema_name, m.schema_data)
        for m in copied
    ]


def test_writer_rejects_mismatched_schema_and_keeps_nothing(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    pose = fm.pose_in_frame(T0, "world", (0, 0, 0), (0, 0, 0, 1))
    with pytest.raises(UnlocError, match=r"message is foxglove.PoseInFrame, not foxglove.PointCloud"):  # noqa: SIM117
        with McapWriter(path) as w:
            w.write("/p", fm.POSE_IN_FRAME, pose, T0)
            w.write("/q", fm.POINT_CLOUD, pose, T0)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("compression", ["none", "lz4", "zstd"])
def test_message_data_is_plain_bytes_for_every_codec(tmp_path: Path, compression: str) -> None:
    # Uncompressed chunks are parsed in place: each message must still come out as bytes of its own,
    # through the index and when a file without a summary is streamed.
    path = tmp_path / f"{compression}.mcap"
    rng = np.random.default_rng(7)  # incompressible, so every codec writes several chunks
    messages = [fm.compressed_image(rng.bytes(1000 + i), "png", T0 + i, "radar") for i in range(30)]
    with McapWriter(path, chunk_size=4000, compression=compression) as w:
        for i, msg in enumerate(messages):
            w.write("/radar", fm.COMPRESSED_IMAGE, msg, T0 + i)
    expected = [msg.SerializeToString() for msg in messages]
    cut = tmp_path / f"{compression}-cut.mcap"
    cut.write_bytes(path.read_bytes()[: int(path.stat().st_size * 0.7)])
    with McapReader(path) as r:
        indexed = list(r.messages())
    with McapReader(cut, tolerate_damage=True) as r:
        assert not r.indexed
        streamed = list(r.messages())
    assert [type(m.data) for m in indexed] == [bytes] * len(expected)
    assert [m.data for m in indexed] == expected
    assert 0 < len(streamed) < len(expected)
    assert [type(m.data) for m in streamed] == [bytes] * len(streamed)
    assert [m.data for m in streamed] == expected[: len(streamed)]
