"""The project's MCAP reader (its indexed path) against the `mcap` package's reader, side by side.

Both read the same files, written by the project's writer: the six sensor streams of a drive at real
sizes (LiDAR clouds, Bayer camera mosaics, radar PNGs), once with uncompressed and once with lz4 chunks.
Each round reads every message, and then one topic of the six (the index lets both skip the other
chunks), through `McapReader.messages()` and through `mcap.reader.make_reader(f).iter_messages()`, both in
log-time order; the line gives the seconds and the ratio
project / package (below 1: the project's reader is faster). The figures are best of --rounds.

    .venv/bin/python tools/bench/mcap_reader.py
    .venv/bin/python tools/bench/mcap_reader.py --seconds 10 --rounds 5
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from unloc_stream.mcap import foxglove_msgs as fm
from unloc_stream.mcap.reader import McapReader
from unloc_stream.mcap.writer import McapWriter

T0 = 1547131046353776000
STREAMS = (("/velodyne_left", 20.0), ("/velodyne_right", 20.0), ("/mono_left", 16.0), ("/mono_right", 16.0),
           ("/mono_rear", 16.0), ("/radar", 4.0))


def write_drive(path: Path, seconds: float, compression: str) -> int:
    """A drive's six streams at their rates; the file's size."""
    rng = np.random.default_rng(0)
    cloud = np.zeros(30_000, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    for name in ("x", "y", "z", "intensity"):
        cloud[name] = rng.normal(0, 20, cloud.shape[0])
    image = rng.integers(0, 255, (960, 1280), dtype=np.uint8)
    radar = rng.integers(0, 255, 400 * 3779, dtype=np.uint8).tobytes()  # a polar scan's PNG-sized bytes
    events = sorted((T0 + round(k * 1e9 / rate), topic) for topic, rate in STREAMS
                    for k in range(int(seconds * rate)))
    with McapWriter(path, compression=compression) as w:
        for ts, topic in events:
            frame = topic.lstrip("/")
            if topic.startswith("/velodyne"):
                w.write(topic, fm.POINT_CLOUD, fm.point_cloud(cloud, ts, frame), ts)
            elif topic == "/radar":
                w.write(topic, fm.COMPRESSED_IMAGE, fm.compressed_image(radar, "png", ts, frame), ts)
            else:
                w.write(topic, fm.RAW_IMAGE, fm.raw_image(image, "bayer_rggb8", ts, frame), ts)
    return path.stat().st_size


def ours(path: Path, topics: list[str] | None) -> int:
    n = 0
    with McapReader(path) as reader:
        for m in reader.messages(topics=topics):
            n += len(m.data)
    return n


def package(path: Path, topics: list[str] | None) -> int:
    from mcap.reader import make_reader

    n = 0
    with open(path, "rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=topics, log_time_order=True):
            n += len(message.data)
    return n


def best(fn: Callable[[Path, list[str] | None], int], path: Path, topics: list[str] | None, rounds: int
         ) -> tuple[float, int]:
    times, got = [], 0
    for _ in range(rounds):
        start = time.perf_counter()
        got = fn(path, topics)
        times.append(time.perf_counter() - start)
    return min(times), got


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=4.0, help="seconds of drive per file (default 4)")
    ap.add_argument("--rounds", type=int, default=3, help="reads per reader and case; the best counts")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="unloc-bench-reader-") as tmp:
        for compression in ("none", "lz4"):
            path = Path(tmp) / f"drive-{compression}.mcap"
            size = write_drive(path, args.seconds, compression)
            for label, topics in (("every topic", None), ("one topic (/radar)", ["/radar"])):
                t_ours, n_ours = best(ours, path, topics, args.rounds)
                t_pkg, n_pkg = best(package, path, topics, args.rounds)
                if n_ours != n_pkg:
                    raise SystemExit(f"{path}: the readers disagree ({n_ours} against {n_pkg} bytes)")
                print(f"{compression:>4} chunks, {size / 1e6:6.0f} MB, {label:<19}: project {t_ours:6.3f} s, "
                      f"package {t_pkg:6.3f} s, ratio {t_ours / t_pkg:4.2f} "
                      f"({n_ours / 1e6:.0f} MB of messages)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
