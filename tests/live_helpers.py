"""Shared pieces of the live (Zenoh) tests: tiny MCAP drives, a tiny checkpoint, processes, bounded waits."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from unloc_stream.rig import default_sensors

REPO = Path(__file__).resolve().parents[1]
T0 = 1_547_131_046_000_000_000
LIDAR_HZ = 20.0
CAMERA_HZ = 10.0
GT_TOPIC = "/ground_truth/velodyne_left"


def _cloud(rng: np.random.Generator, n: int) -> np.ndarray:
    pts = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"),
                             ("ring", "<u2"), ("time", "<f4")])
    for name in ("x", "y", "z"):
        pts[name] = rng.normal(0, 8, n)
    pts["intensity"] = rng.uniform(0, 1, n)
    pts["ring"] = rng.integers(0, 32, n)
    return pts


SENSORS = ("velodyne_left", "velodyne_right", "mono_left")
OFFSETS_NS = {"velodyne_left": 0, "velodyne_right": 7_000_000, "mono_left": 3_000_000}


def write_drive(path: Path, seconds: float = 2.0, sensors: tuple[str, ...] = SENSORS,
                ground_truth: bool = True, extra_topics: bool = True,
                file_records: bool = False) -> dict[str, int]:
    """A tiny drive with McapWriter: LiDARs at 20 Hz, the camera at 10 Hz, ground truth and tf_static
    (with `file_records`: a metadata record and a calibration attachment too)."""
    from unloc_stream.mcap import foxglove_msgs as fm
    from unloc_stream.mcap.writer import McapWriter

    rng = np.random.default_rng(7)
    counts: dict[str, int] = {}
    events: list[tuple[int, str]] = []
    for sensor in sensors:
        hz = CAMERA_HZ if sensor.startswith("mono") else LIDAR_HZ
        offset = OFFSETS_NS.get(sensor, 1_000_000)
        events += [(T0 + offset + int(i * 1e9 / hz), sensor) for i in range(int(seconds * hz))]
    events.sort()
    with McapWriter(path) as w:
        if file_records:
            w.add_metadata("dataset", {"name": "test drive", "utm_zone": "30U"})
            w.add_attachment("calib/mono_left.txt", b"fx 400\nfy 400\n", "text/plain", T0, T0 - 5)
        if extra_topics:
            for sensor in sensors:
                w.write("/tf_static", "foxglove.FrameTransform",
                        fm.frame_transform(T0, "base_link", sensor, (1.0, 0.0, -1.5), (0, 0, 0, 1)), T0)
                counts["/tf_static"] = counts.get("/tf_static", 0) + 1
        for t, sensor in events:
            if sensor.startswith("velodyne"):
                msg = fm.point_cloud(_cloud(rng, 300), t, sensor)
                w.write(f"/{sensor}", "foxglove.PointCloud", msg, t)
            else:
                img = rng.integers(0, 255, (24, 32), dtype=np.uint8)
                w.write(f"/{sensor}", "foxglove.RawImage", fm.raw_image(img, "bayer_rggb8", t, sensor), t)
            counts[f"/{sensor}"] = counts.get(f"/{sensor}", 0) + 1
            if ground_truth and sensor == "velodyne_left":
                x = (t - T0) / 1e9 * 5.0
                w.write(GT_TOPIC, "foxglove.PoseInFrame",
                        fm.pose_in_frame(t, "map", (100.0 + x, 200.0, 0.0), (0, 0, 0, 1)), t)
                counts[GT_TOPIC] = counts.get(GT_TOPIC, 0) + 1
    return counts


def write_no_sensor_file(path: Path) -> None:
    """An MCAP with only a ground-truth channel (no sensor topic)."""
    from unloc_stream.mcap import foxglove_msgs as fm
    from unloc_stream.mcap.writer import McapWriter

    with McapWriter(path) as w:
        for i in range(3):
            t = T0 + i * 50_000_000
            pose = fm.pose_in_frame(t, "map", (0, 0, 0), (0, 0, 0, 1))
            w.write(GT_TOPIC, "foxglove.PoseInFrame", pose, t)


def tiny_checkpoint(path: Path, sensors: tuple[str, ...] = SENSORS, meta: dict | None = None) -> Path:
    """A random-weight checkpoint of a very small custom preset (fast on CPU); `meta` as training writes it
    (the frame of its poses, say)."""
    import torch

    from unloc_core.checkpoint import save_checkpoint
    from unloc_core.config import preset
    from unloc_core.model import UnLoc
    from unloc_core.normalize import PoseNormalizer

    torch.manual_seed(0)
    cfg = preset("small", grid_size=(16, 12, 8), max_points=256, image_size=32, radar_size=32, cb_channels=8,
                 cbd_channels=(8, 8, 8, 8), point_mlp=(8, 8), resnet_width=8, resnet_layers=(1, 1),
                 ft_channels=((8,), (8,), (8,)), feature_dim=16, num_slots=2, slot_iters=1,
                 slot_mlp_hidden=16, shared_fc=(16,), head_fc=(16,))
    chosen = default_sensors().subset(sensors)
    save_checkpoint(path, UnLoc(cfg, chosen), PoseNormalizer((100.0, 200.0, 0.0), 10.0), chosen, meta)
    return path


def unloc(*args: str) -> list[str]:
    """The command line of `unloc ARGS` run with this interpreter."""
    return [sys.executable, "-m", "unloc_stream", *args]


def child_env() -> dict[str, str]:
    """Environment of child processes: one torch thread each (the machine has 2 cores, shared)."""
    env = dict(os.environ)
    env.update({"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"})
    return env


class Procs:
    """Started processes, all killed at the end of a test."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, args: list[str]) -> subprocess.Popen:
        """Start `args` with stdout/stderr in files of the log folder."""
        out = open(self.log_dir / f"{name}.out", "wb")  # noqa: SIM115 - closed with the process
        err = open(self.log_dir / f"{name}.err", "wb")  # noqa: SIM115
        proc = subprocess.Popen(args, stdout=out, stderr=err, env=child_env(), cwd=REPO)
        self.procs[name] = proc
        return proc

    def stderr(self, name: str) -> str:
        """What a process wrote on stderr so far."""
        return (self.log_dir / f"{name}.err").read_text(errors="replace")

    def stdout(self, name: str) -> str:
        """What a process wrote on stdout so far."""
        return (self.log_dir / f"{name}.out").read_text(errors="replace")

    def stop(self, name: str, sig: int = signal.SIGINT, timeout_s: float = 20.0) -> int:
        """Signal a process and wait (bounded) for it; kill it if it hangs."""
        proc = self.procs[name]
        if proc.poll() is None:
            proc.send_signal(sig)
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
                raise AssertionError(f"{name} did not stop within {timeout_s} s on signal {sig}") from None
        return int(proc.returncode)

    def kill_all(self) -> None:
        """SIGKILL whatever still runs."""
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.kill()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=10)


@contextlib.contextmanager
def processes(log_dir: Path) -> Iterator[Procs]:
    """A Procs whose processes are killed however the test ends."""
    procs = Procs(log_dir)
    try:
        yield procs
    finally:
        procs.kill_all()


def wait_for(pred: Callable[[], Any], timeout_s: float, what: str, poll_s: float = 0.05) -> Any:
    """Poll `pred` until it returns something truthy; AssertionError naming `what` after the timeout."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = pred()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)


def session(port: int, mode: str = "peer", listen: bool = False) -> Any:
    """A test-side Zenoh session on the test's loopback network."""
    from unloc_stream.live.config import ZenohOptions, open_session

    ep = f"tcp/127.0.0.1:{port}"
    if listen:
        return open_session(ZenohOptions(mode, [], [ep]))
    return open_session(ZenohOptions(mode, [ep], ["tcp/127.0.0.1:0"] if mode == "peer" else []))


def query(sess: Any, key: str, request: dict[str, Any], timeout_s: float = 10.0) -> dict[str, Any]:
    """A msgpack request to a queryable, retried until it answers (bounded)."""
    import msgpack

    def once() -> dict[str, Any] | None:
        for reply in sess.get(key, payload=msgpack.packb(request), timeout=0.5):
            if reply.ok is not None:
                return msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
        return None

    return wait_for(once, timeout_s, f"an answer on {key}")


class EstimateTap:
    """Collect the JSON estimates a worker publishes (test-side subscriber)."""

    def __init__(self, sess: Any, prefix: str, name: str) -> None:
        import threading

        import zenoh

        self.items: list[tuple[float, dict[str, Any]]] = []
        self._lock = threading.Lock()
        key = f"{prefix}/unloc/estimate/{name}"
        self._sub = sess.declare_subscriber(key, zenoh.handlers.Callback(self._on))

    def _on(self, sample: Any) -> None:
        with self._lock:
            self.items.append((time.monotonic(), json.loads(sample.payload.to_bytes())))

    def since(self, t: float) -> list[dict[str, Any]]:
        """Estimates received after monotonic time t."""
        with self._lock:
            return [e for at, e in self.items if at > t]

    def close(self) -> None:
        """Undeclare the subscriber."""
        self._sub.undeclare()
