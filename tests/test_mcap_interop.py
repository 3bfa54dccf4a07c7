"""Independent checks: pymcap-cli (no code shared with `mcap`) accepts our files; we read others' files."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import CompressionType, Writer
from mcap_chunks import chunks, zstd_at

from unloc_stream.errors import UnlocError
from unloc_stream.mcap import foxglove_msgs as fm
from unloc_stream.mcap import schemas
from unloc_stream.mcap.reader import McapReader, PointCloudMsg, PoseMsg, decode
from unloc_stream.mcap.writer import McapWriter

PYMCAP = Path(sys.executable).parent / "pymcap-cli"
T0 = 1547131046353776000
DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2"), ("time", "<f4")]
)


def doctor(path: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "COLUMNS": "200"}
    return subprocess.run(
        [str(PYMCAP), "doctor", str(path)], capture_output=True, text=True, timeout=60, env=env
    )


def write_everything(path: Path, compression: str) -> None:
    """One file with every kind of message, metadata and attachments, several chunks."""
    pts = np.zeros(300, DTYPE)
    pts["x"] = np.arange(300)
    with McapWriter(path, compression=compression, chunk_size=20_000) as w:
        w.add_metadata("dataset", {"name": "oxford"})
        w.add_attachment("calib.txt", b"fx fy cx cy\n400 400 500 500\n", "text/plain", T0)
        w.write(
            "/tf_static",
            fm.FRAME_TRANSFORM,
            fm.frame_transform(T0, "vehicle", "radar", (0, 0, 0), (0, 0, 0, 1)),
            T0,
        )
        for i in range(8):
            ts = T0 + i * 50_000_000
            w.write("/velodyne_left", fm.POINT_CLOUD, fm.point_cloud(pts, ts, "velodyne_left"), ts)
            w.write(
                "/mono_left",
                fm.RAW_IMAGE,
                fm.raw_image(np.full((40, 50), i, np.uint8), "bayer_rggb8", ts, "mono_left"),
                ts,
            )
            w.write(
                "/radar",
                fm.COMPRESSED_IMAGE,
                fm.compressed_image(b"\x89PNG" + bytes(100), "png", ts, "radar"),
                ts,
            )
            w.write("/gps/ins", fm.POSE_IN_FRAME, fm.pose_in_frame(ts, "world", (i, 0, 0), (0, 0, 0, 1)), ts)
            w.write("/gps/fix", fm.LOCATION_FIX, fm.location_fix(ts, "gps", 51.7, -1.2, 100.0), ts)
            w.write(
                "/unloc/estimate/fused",
                "unloc.PoseEstimate",
                {
                    "timestamp_ns": ts,
                    "frame_id": "world",
                    "pose": {
                        "position": {"x": i, "y": 0, "z": 0},
                        "orientation": {"x": 0, "y": 0, "z": 0, "w": 1},
                    },
                    "combination": "fused",
                    "sensors": [],
                    "model_id": "m",
                    "latency_ms": 1.0,
                },
                ts,
            )
        w.add_metadata("late", {"k": "v"})


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_pymcap_doctor_accepts_every_file_kind_the_writer_produces(tmp_path: Path, compression: str) -> None:
    full = tmp_path / f"full-{compression}.mcap"
    write_everything(full, compression)
    files = [full]
    if compression == "zstd":
        empty = tmp_path / "empty.mcap"
        McapWriter(empty).close()
        raw = tmp_path / "raw.mcap"
        with McapReader(full) as r, McapWriter(raw) as w:
            topics = r.topics()
            for m in r.messages():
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
        files += [empty, raw]
    for path in files:
        result = doctor(path)
        assert result.returncode == 0, f"{path.name}: {result.stdout}\n{result.stderr}"
        assert "passed MCAP doctor checks" in " ".join(result.stdout.split())
    with McapReader(full) as r:
        assert {c.topic: c.count for c in r.channels()} == {
            "/tf_static": 1,
            "/velodyne_left": 8,
            "/mono_left": 8,
            "/radar": 8,
            "/gps/ins": 8,
            "/gps/fix": 8,
            "/unloc/estimate/fused": 8,
        }
        assert r.scan().damage is None and r.scan().chunks > 3


def test_pymcap_doctor_rejects_a_damaged_file(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    write_everything(path, "zstd")
    path.write_bytes(path.read_bytes()[:-100])
    assert doctor(path).returncode != 0


def test_reader_reads_a_foxglove_sdk_file(tmp_path: Path) -> None:
    import foxglove
    from foxglove import channels, messages

    path = tmp_path / "sdk.mcap"
    ctx = foxglove.Context()
    writer = foxglove.open_mcap(str(path), context=ctx)
    pts = np.zeros(20, DTYPE)
    pts["x"] = np.arange(20)
    pts["ring"] = 7
    fields = [
        messages.PackedElementField(
            name=n,
            offset=DTYPE.fields[n][1],
            type=messages.PackedElementFieldNumericType.Uint16
            if n == "ring"
            else messages.PackedElementFieldNumericType.Float32,
        )
        for n in DTYPE.names
    ]
    cloud = channels.PointCloudChannel("/lidar", context=ctx)
    poses = channels.PoseInFrameChannel("/gps/ins", context=ctx)
    estimates = foxglove.Channel(
        "/unloc/estimate/fused", schema=schemas.load("unloc.PoseEstimate"), context=ctx
    )
    for i in range(3):
        ts = T0 + i * 100_000_000
        stamp = messages.Timestamp(ts // 1_000_000_000, ts % 1_000_000_000)
        cloud.log(
            messages.PointCloud(
                timestamp=stamp,
                frame_id="lidar",
                point_stride=DTYPE.itemsize,
                fields=fields,
                data=pts.tobytes(),
            ),
            log_time=ts,
        )
        poses.log(
            messages.PoseInFrame(
                timestamp=stamp,
                frame_id="world",
                pose=messages.Pose(
                    position=messages.Vector3(x=1.0 + i, y=2.0, z=3.0),
                    orientation=messages.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
                ),
            ),
            log_time=ts + 1,
        )
        estimates.log(
            {
                "timestamp_ns": ts,
                "frame_id": "world",
                "pose": {
                    "position": {"x": i, "y": 0, "z": 0},
                    "orientation": {"x": 0, "y": 0, "z": 0, "w": 1},
                },
                "combination": "fused",
                "sensors": [],
                "model_id": "m",
                "latency_ms": 1.0,
            },
            log_time=ts + 2,
        )
    writer.write_metadata("dataset", {"name": "sdk"})
    writer.close()

    with McapReader(path) as r:
        assert r.indexed
        msgs = list(r.messages())
        assert [m.log_time_ns for m in msgs] == [T0 + i * 100_000_000 + k for i in range(3) for k in range(3)]
        assert [(m.name, m.data) for m in r.metadata()] == [("dataset", {"name": "sdk"})]
        assert {c.topic: c.count for c in r.channels()} == {
            "/lidar": 3,
            "/gps/ins": 3,
            "/unloc/estimate/fused": 3,
        }
    first = decode(msgs[0])
    assert isinstance(first, PointCloudMsg) and first.timestamp_ns == T0
    assert first.points.tobytes() == pts.tobytes() and first.points.dtype.names == DTYPE.names
    pose = decode(msgs[4])
    assert isinstance(pose, PoseMsg) and pose.timestamp_ns == T0 + 100_000_000
    np.testing.assert_array_equal(pose.position, [2.0, 2.0, 3.0])
    assert decode(msgs[8])["pose"]["position"]["x"] == 2


@pytest.mark.parametrize("chunked", [True, False])
def test_reader_reads_a_raw_mcap_writer_file(tmp_path: Path, chunked: bool) -> None:
    path = tmp_path / "raw.mcap"
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.LZ4, use_chunking=chunked, chunk_size=200)
        w.start(profile="", library="test")
        pose_schema = w.register_schema(fm.POSE_IN_FRAME, "protobuf", fm.schema_data(fm.POSE_IN_FRAME))
        json_schema = w.register_schema("unloc.Sample", "jsonschema", schemas.schema_bytes("unloc.Sample"))
        poses = w.register_channel("/gps/ins", "protobuf", pose_schema)
        notes = w.register_channel("/notes", "json", json_schema)
        # Written out of log-time order: the indexed reader must sort them.
        for i in (3, 1, 4, 0, 2):
            ts = T0 + i * 1000
            w.add_message(
                poses,
                ts,
                fm.pose_in_frame(ts, "world", (i, -i, 0.5), (0, 0, 0, 1)).SerializeToString(),
                ts,
                sequence=i,
            )
            w.add_message(notes, ts + 1, json.dumps({"i": i}).encode(), ts + 1)
        w.add_attachment(T0, T0, "a.bin", "application/octet-stream", b"\x00\x01")
        w.finish()
    with McapReader(path) as r:
        assert r.indexed is chunked
        got = [(m.topic, m.log_time_ns, m.sequence) for m in r.messages(topics=["/gps/ins"])]
        positions = [decode(m).position[0] for m in r.messages(topics=["/gps/ins"])]
        notes_read = []
        for m in r.messages(topics=["/notes"]):
            assert r.attachment("a.bin") == b"\x00\x01"  # other reads may interleave with an iteration
            notes_read.append(decode(m)["i"])
        assert r.attachment("a.bin") == b"\x00\x01"
    if chunked:
        assert got == [("/gps/ins", T0 + i * 1000, i) for i in range(5)]
        assert positions == [0, 1, 2, 3, 4] and notes_read == [0, 1, 2, 3, 4]
    else:  # streamed in file order
        assert got == [("/gps/ins", T0 + i * 1000, i) for i in (3, 1, 4, 0, 2)]
        assert positions == [3, 1, 4, 0, 2] and notes_read == [3, 1, 4, 0, 2]


def test_protobuf_schemas_are_self_contained_file_descriptor_sets(tmp_path: Path) -> None:
    """What Foxglove does: decode each message from its channel's schema bytes alone (no generated code)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    path = tmp_path / "fds.mcap"
    write_everything(path, "zstd")
    seen = set()
    with McapReader(path) as r:
        for m in r.messages():
            if m.message_encoding != "protobuf" or m.schema_name in seen:
                continue
            seen.add(m.schema_name)
            fds = descriptor_pb2.FileDescriptorSet.FromString(m.schema_data)
            pool = descriptor_pool.DescriptorPool()
            for file in fds.file:  # dependencies come first, so each file's imports are already there
                pool.Add(file)
            cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(m.schema_name))
            dynamic = cls.FromString(m.data)
            generated = fm.message_class(m.schema_name).FromString(m.data)
            assert dynamic.SerializeToString(deterministic=True) == generated.SerializeToString(
                deterministic=True
            )
            assert dynamic.timestamp.seconds == T0 // 1_000_000_000
    assert seen == {
        fm.FRAME_TRANSFORM,
        fm.POINT_CLOUD,
        fm.RAW_IMAGE,
        fm.COMPRESSED_IMAGE,
        fm.POSE_IN_FRAME,
        fm.LOCATION_FIX,
    }


def test_the_writer_checksums_with_libdeflate_giving_zlibs_values() -> None:
    """The project's writer checksums with libdeflate through a private instance of the package's writer
    module; `mcap.writer` itself is left as the package made it."""
    import zlib

    import mcap.writer
    from deflate import crc32

    from unloc_stream.mcap import writer as ours

    lib = ours._LIBRARY_WRITER
    assert lib.zlib.crc32 is crc32 and mcap.writer.zlib is zlib and mcap.writer.zstandard is not ours._ZSTD
    data = os.urandom(1 << 20)
    assert lib.zlib.crc32(data) == zlib.crc32(data)
    assert lib.zlib.crc32(data[7:], lib.zlib.crc32(data[:7])) == zlib.crc32(data)
    assert lib.zlib.crc32(b"") == 0


def _write_compressible(path: Path, level: int | None, frames: int = 12) -> list[bytes]:
    """Point clouds that compress (a smooth scene), written with zstd at `level` (None: the default)."""
    rng = np.random.default_rng(5)
    sent = []
    extra = {} if level is None else {"zstd_level": level}
    with McapWriter(path, compression="zstd", flush_interval_s=None, chunk_size=1 << 18, **extra) as w:
        for i in range(frames):
            pts = np.zeros(20_000, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
            pts["x"] = np.round(np.linspace(0, 50, pts.size) + rng.normal(0, 0.01, pts.size), 2)
            pts["intensity"] = np.arange(pts.size) % 7
            msg = fm.point_cloud(pts, 1_000 + i, "velodyne_left")
            sent.append(msg.SerializeToString())
            w.write("/velodyne_left", fm.POINT_CLOUD, msg, 1_000 + i)
    return sent


@pytest.mark.parametrize("level", [None, 1, 9, -3])
def test_zstd_chunks_are_zstds_own_bytes_at_the_writers_level(tmp_path: Path, level: int | None) -> None:
    import zstandard

    path = tmp_path / "z.mcap"
    sent = _write_compressible(path, level)
    found = chunks(path)
    assert len(found) >= 3 and {c.compression for c in found} == {"zstd"}
    for c in found:
        plain = zstandard.decompress(c.data)
        assert len(plain) == c.uncompressed_size
        # None: what the mcap package itself writes (zstandard.compress, level 3).
        assert (c.data == zstandard.compress(plain)) if level is None else zstd_at(c, level)
    with McapReader(path) as r:
        assert [m.data for m in r.messages()] == sent


def test_two_writers_on_two_threads_keep_their_own_zstd_levels(tmp_path: Path) -> None:
    import threading

    paths = {1: tmp_path / "fast.mcap", 9: tmp_path / "small.mcap"}
    threads = [threading.Thread(target=_write_compressible, args=(p, lv, 20)) for lv, p in paths.items()]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    for level, path in paths.items():
        assert all(zstd_at(c, level) for c in chunks(path))
    assert not any(zstd_at(c, 1) for c in chunks(paths[9]))
    assert paths[9].stat().st_size < paths[1].stat().st_size


def test_a_zstd_level_zstd_lacks_is_refused(tmp_path: Path) -> None:
    with pytest.raises(UnlocError, match=r"zstd level 23: must be within -7\.\.22"):
        McapWriter(tmp_path / "x.mcap", zstd_level=23)
    assert not list(tmp_path.iterdir())
