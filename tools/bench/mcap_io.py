"""Benchmark the MCAP layer: chunk compression (zstd, lz4, none), writer and reader throughput.

Point clouds are the two real Apollo-SouthBay scans (alternating, so no two neighbours in a chunk are
equal), radar frames the five real Navtech PNGs, camera frames a synthetic 1280x960 Bayer mosaic
(no real camera image is available). Run: `.venv/bin/python tools/bench/mcap_io.py [--frames N]`.

`--rewrite FILE` instead writes every message of a converted drive through the converter's writer
(size-only chunks) with each codec: the writer's MB/s and CPU per second of drive, which bound how
fast `unloc convert` can go however many decoder processes it has. `--read FILE` reads every
message of a file through `McapReader` (each chunk's CRC checked) and prints MB/s and CPU.

    .venv/bin/python tools/bench/mcap_io.py --rewrite drive.mcap
    .venv/bin/python tools/bench/mcap_io.py --rewrite drive.mcap --codecs zstd,zstd:1
    .venv/bin/python tools/bench/mcap_io.py --read drive.mcap --rounds 3
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tools.fixtures.realdata import REALDATA
from unloc_stream.mcap import foxglove_msgs as fm
from unloc_stream.mcap.reader import McapReader, decode
from unloc_stream.mcap.writer import McapWriter

LIDAR = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2"), ("time", "<f4")]
)
T0 = 1547131046353776000


def apollo_clouds() -> list[np.ndarray]:
    """The two real Apollo scans as the project's LiDAR layout (ring from the elevation angle)."""
    from pypcd4 import PointCloud

    out = []
    for name in ("apollo_21_36822.pcd", "apollo_21_38908.pcd"):
        raw = PointCloud.from_path(REALDATA / "apollo-southbay" / name).numpy()
        pts = np.zeros(raw.shape[0], LIDAR)
        pts["x"], pts["y"], pts["z"], pts["intensity"] = raw[:, 0], raw[:, 1], raw[:, 2], raw[:, 3]
        elevation = np.degrees(np.arctan2(raw[:, 2], np.hypot(raw[:, 0], raw[:, 1])))
        pts["ring"] = np.clip(np.round((elevation + 25.0) / 26.9 * 63), 0, 63)
        pts["time"] = raw[:, 4] - raw[:, 4].min()
        out.append(pts)
    return out


def bayer_frames(n: int) -> list[np.ndarray]:
    """Synthetic camera mosaics: smooth gradients plus sensor noise, 1280x960."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:960, 0:1280]
    base = (96 + 60 * np.sin(xx / 90.0) * np.cos(yy / 70.0)).astype(np.float32)
    return [np.clip(base + rng.normal(0, 6, base.shape) + 10 * i, 0, 255).astype(np.uint8) for i in range(n)]


def radar_pngs() -> list[bytes]:
    return [p.read_bytes() for p in sorted((REALDATA / "oxford-radar").glob("*.png"))]


def bench_write(
    path: Path, kind: str, frames: int, compression: str, payload: list
) -> tuple[float, int, int]:
    """Seconds, message bytes in, file bytes out."""
    raw = 0
    start = time.perf_counter()
    with McapWriter(path, compression=compression) as w:
        for i in range(frames):
            ts = T0 + i * 50_000_000
            item = payload[i % len(payload)]
            if kind == "lidar":
                msg = fm.point_cloud(item, ts, "velodyne_left")
                w.write("/velodyne_left", fm.POINT_CLOUD, msg, ts)
            elif kind == "camera":
                msg = fm.raw_image(item, "bayer_rggb8", ts, "mono_left")
                w.write("/mono_left", fm.RAW_IMAGE, msg, ts)
            else:
                msg = fm.compressed_image(item, "png", ts, "radar")
                w.write("/radar", fm.COMPRESSED_IMAGE, msg, ts)
            raw += msg.ByteSize()
    return time.perf_counter() - start, raw, path.stat().st_size


def bench_read(path: Path) -> tuple[float, int]:
    start = time.perf_counter()
    n = 0
    with McapReader(path) as r:
        for m in r.messages():
            decode(m)
            n += 1
    return time.perf_counter() - start, n


def bench_small(path: Path, n: int) -> float:
    """Messages per second for small PoseInFrame messages (the per-message overhead)."""
    msgs = [fm.pose_in_frame(T0 + i, "world", (i, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)) for i in range(n)]
    start = time.perf_counter()
    with McapWriter(path) as w:
        for i, msg in enumerate(msgs):
            w.write("/gps/ins", fm.POSE_IN_FRAME, msg, T0 + i)
    return n / (time.perf_counter() - start)


def bench_rewrite(src: Path, codecs: tuple[str, ...] = ("lz4", "none", "zstd")) -> None:
    """The converter's writer alone on a converted drive's messages, held in memory.

    A codec `zstd:N` is zstd at level N (plain `zstd`: the writer's default level, 3)."""
    with McapReader(src) as r:
        msgs = list(r.messages())
    if not msgs:
        raise SystemExit(f"{src}: no messages")
    total = sum(len(m.data) for m in msgs)
    span = (max(m.log_time_ns for m in msgs) - min(m.log_time_ns for m in msgs)) / 1e9
    print(f"{src}: {len(msgs)} messages, {total / 1e6:.0f} MB, {span:.1f} s of drive")
    with tempfile.TemporaryDirectory() as tmp:
        for codec in codecs:
            name, _, level = codec.partition(":")
            out = Path(tmp) / f"rewrite-{name}{level}.mcap"
            t0, c0 = time.perf_counter(), os.times()
            extra = {"zstd_level": int(level)} if level else {}
            with McapWriter(out, flush_interval_s=None, compression=name, write_behind=True, **extra) as w:
                for m in msgs:
                    w.write_raw(
                        m.topic, m.schema_name, m.message_encoding, m.schema_encoding, m.schema_data,
                        m.data, m.log_time_ns, m.publish_time_ns, m.sequence,
                    )
            wall, c1 = time.perf_counter() - t0, os.times()
            cpu = (c1.user - c0.user) + (c1.system - c0.system)
            print(
                f"{codec:7} {out.stat().st_size / 1e6:7.0f} MB  {wall:6.2f} s wall  {cpu:6.2f} s CPU  "
                f"{total / 1e6 / wall:5.0f} MB/s  writer CPU per drive second {cpu / span:.2f} "
                f"(at most {span / cpu:.1f}x real time)"
            )
            out.unlink()


def bench_read_file(src: Path, rounds: int) -> None:
    """Every message of `src` through the reader (the index, each chunk's CRC, the message bytes)."""
    for i in range(rounds):
        t0, c0 = time.perf_counter(), os.times()
        count = nbytes = 0
        with McapReader(src) as r:
            for m in r.messages():
                count += 1
                nbytes += len(m.data)
        wall, c1 = time.perf_counter() - t0, os.times()
        cpu = (c1.user - c0.user) + (c1.system - c0.system)
        print(f"round {i + 1}: {count} messages, {nbytes / 1e6:.0f} MB in {wall:.2f} s wall, "
              f"{cpu:.2f} s CPU: {nbytes / 1e6 / wall:.0f} MB/s")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=40, help="messages per kind and codec")
    parser.add_argument("--small", type=int, default=50_000, help="small messages for the overhead figure")
    parser.add_argument("--rewrite", type=Path, help="time the converter's writer on this drive's messages")
    parser.add_argument("--read", type=Path, help="time reading every message of this file")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of --read")
    parser.add_argument("--codecs", default="lz4,none,zstd",
                        help="codecs of --rewrite, comma-separated; zstd:N is zstd at level N")
    args = parser.parse_args()
    if args.read is not None:
        bench_read_file(args.read, args.rounds)
        return
    if args.rewrite is not None:
        bench_rewrite(args.rewrite, tuple(args.codecs.split(",")))
        return
    payloads = {"lidar": apollo_clouds(), "camera": bayer_frames(4), "radar": radar_pngs()}
    print(f"{'kind':8} {'codec':6} {'MB in':>8} {'ratio':>6} {'write MB/s':>10} {'read+decode MB/s':>16}")
    with tempfile.TemporaryDirectory() as tmp:
        for kind, payload in payloads.items():
            for codec in ("zstd", "lz4", "none"):
                path = Path(tmp) / f"{kind}-{codec}.mcap"
                secs, raw, size = bench_write(path, kind, args.frames, codec, payload)
                rsecs, n = bench_read(path)
                assert n == args.frames
                print(
                    f"{kind:8} {codec:6} {raw / 1e6:8.1f} {raw / size:6.2f} {raw / 1e6 / secs:10.0f} "
                    f"{raw / 1e6 / rsecs:16.0f}"
                )
                path.unlink()
        rate = bench_small(Path(tmp) / "small.mcap", args.small)
        print(f"small PoseInFrame messages: {rate:,.0f} messages/s written")


if __name__ == "__main__":
    main()
