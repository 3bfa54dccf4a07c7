"""Benchmark the live path: raw Zenoh against replay -> worker and replay -> recorder, then all six sensors.

1. Raw zenoh-python, for each sensor's payload size: put -> callback latency (paced at the sensor's
   rate) and throughput (flat out), publisher and subscriber in two processes; then the same latency
   with the worker's handler (a RingChannel(1) drained by a receiver thread) instead of a callback,
   which tells the cost of that hand-off apart from the project's code. 1c: the six streams at their
   real rates through raw zenoh-python in the pipeline's topology (an idle subscriber as the hub, in
   the recorder's place, and a measuring one that joins it, in the worker's), the baseline for part 3.
   1d: the same with the hub appending every payload to a file, the least any recorder does: what
   writing the drive costs the measuring subscriber on this machine, whoever writes it.
2. The same payloads through the project: `unloc replay` -> `unloc localize` (the worker's receive
   time; the worker selects another sensor so it only receives) and -> `unloc record` (written).
3. All six sensor streams at their real rates for --seconds: frames lost (sent - received - skipped
   by the worker's newest-only ring), latency p50/p99 against 1c (and 1d), the worker's RSS over time, and
   the cores each process kept busy. 3a: the worker only receiving; 3c: a raw callback subscriber in
   its place beside the same replay and recorder (their share of 3a); 3b: the worker predicting.

Payload sizes are the real ones: HDL-32E scans of 34,560 points x 22 bytes, 1024x1024 Bayer mono
images, the real Navtech PNGs of tests/data/realdata. Run:
`.venv/bin/python tools/bench/pipeline.py [--seconds 60] [--json out.json]`; `--idle-priority` has the
recorder write from an idle-priority thread (`unloc record --idle-priority`), `--hogs 2` adds two busy
processes for the whole run (a loaded host), `--worker-pace radar` paces part 3b's worker by the radar.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from tools.bench.host import StealMeter, steal_text  # noqa: E402
from tools.fixtures.realdata import REALDATA  # noqa: E402

T0 = 1_547_131_046_353_776_000
SENSORS = {  # sensor: (rate Hz, kind)
    "velodyne_left": (20.0, "lidar"), "velodyne_right": (20.0, "lidar"),
    "mono_left": (11.1, "camera"), "mono_right": (11.1, "camera"), "mono_rear": (11.1, "camera"),
    "radar": (4.0, "radar"),
}
LIDAR_POINTS = 32 * 1080
NO_SHM_ENV = "UNLOC_BENCH_NO_SHM"
PARTS = ("1", "1b", "1c", "1d", "2", "3a", "3c", "3b")
KINDS = {"lidar": ("velodyne_left", 20.0), "camera": ("mono_left", 11.1), "radar": ("radar", 4.0)}


def _shm() -> bool:
    """Whether this run uses Zenoh's shared-memory transport (yes unless `--no-shm`; the environment
    carries the choice to the spawned subscriber processes)."""
    return os.environ.get(NO_SHM_ENV) != "1"


def zopts(mode: str, connect: list[str], listen: list[str]) -> Any:
    """The benchmark's raw sessions: the project's Zenoh settings, shared memory as `--no-shm` says."""
    from unloc_stream.live.config import ZenohOptions

    return ZenohOptions(mode, connect, listen, shm=_shm())


def payloads() -> dict[str, list[bytes]]:
    """Serialized messages of each kind at real size (a few distinct frames, cycled)."""
    from unloc_stream.mcap import foxglove_msgs as fm
    rng = np.random.default_rng(0)
    out: dict[str, list[bytes]] = {"lidar": [], "camera": [], "radar": []}
    for i in range(3):
        pts = np.zeros(LIDAR_POINTS, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"),
                                      ("ring", "<u2"), ("time", "<f4")])
        az = np.linspace(-np.pi, np.pi, LIDAR_POINTS)
        r = 5 + 40 * rng.random(LIDAR_POINTS)
        pts["x"], pts["y"], pts["z"] = r * np.cos(az), r * np.sin(az), rng.normal(-1, 1, LIDAR_POINTS)
        pts["intensity"], pts["ring"] = rng.random(LIDAR_POINTS), np.arange(LIDAR_POINTS) % 32
        out["lidar"].append(fm.point_cloud(pts, T0 + i, "velodyne_left").SerializeToString())
        img = rng.integers(0, 255, (1024, 1024), dtype=np.uint8)
        out["camera"].append(fm.raw_image(img, "bayer_rggb8", T0 + i, "mono_left").SerializeToString())
    for png in sorted((REALDATA / "oxford-radar").glob("*.png"))[:3]:
        out["radar"].append(fm.compressed_image(png.read_bytes(), "png", T0, "radar").SerializeToString())
    return out


def drive_events(seconds: float) -> list[tuple[int, str, str, int]]:
    """(time ns, sensor, kind, index) of every frame of the six streams at their real rates, in order."""
    events = []
    for k, (sensor, (hz, kind)) in enumerate(SENSORS.items()):
        events += [(T0 + int(i * 1e9 / hz) + k * 731_000, sensor, kind, i) for i in range(int(seconds * hz))]
    return sorted(events)


def write_drive(path: Path, seconds: float, data: dict[str, list[bytes]]) -> dict[str, int]:
    """An MCAP with the six sensor streams at their real rates (payloads written with write_raw)."""
    from unloc_stream.mcap import foxglove_msgs as fm
    from unloc_stream.mcap.writer import McapWriter

    schema = {"lidar": fm.POINT_CLOUD, "camera": fm.RAW_IMAGE, "radar": fm.COMPRESSED_IMAGE}
    events = drive_events(seconds)
    counts: dict[str, int] = {}
    with McapWriter(path, compression="none") as w:
        for t, sensor, kind, i in events:
            name = schema[kind]
            w.write_raw(f"/{sensor}", name, "protobuf", "protobuf", fm.schema_data(name),
                        data[kind][i % len(data[kind])], t, t, i + 1)
            counts[sensor] = counts.get(sensor, 0) + 1
    return counts


# ----- 1. raw zenoh-python -----------------------------------------------------------------------

def _raw_subscriber(port: int, n_expected: int, out: Any, ring: bool = False, key: str = "bench/raw",
                    connect: int | None = None, idle_s: float | None = None,
                    write_to: str | None = None) -> None:
    """Receive n_expected samples on `key` (or, with `idle_s`, until none came for that long); put
    (latency ms, arrival time, last key chunk) of each.

    It listens on `port`, or with `connect` joins the peer listening there (a second subscriber).
    With `write_to` it copies each payload and a thread appends it to that file (the least any
    recorder does)."""
    import queue

    import zenoh

    from unloc_stream.live.config import open_session

    got: list[tuple[float, float, str]] = []
    done = threading.Event()
    backlog: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()

    def write() -> None:
        with open(write_to, "wb") as f:  # type: ignore[arg-type]
            while (chunk := backlog.get()) is not None:
                f.write(chunk)

    writer = threading.Thread(target=write, daemon=True) if write_to else None
    if writer is not None:
        writer.start()

    def on(sample: Any) -> None:
        now = time.time()
        lat = (now - sample.timestamp.get_time_as_ntp64().as_secs_f64()) * 1e3
        got.append((lat, now, str(sample.key_expr).rsplit("/", 1)[-1]))
        if writer is not None:
            backlog.put(sample.payload.to_bytes())
        if len(got) >= n_expected:
            done.set()

    def drain(sub: Any) -> None:
        while not done.is_set():
            try:
                on(sub.handler.recv())
            except Exception:  # undeclared
                return

    net = zopts("peer", [], [f"tcp/127.0.0.1:{port}"]) if connect is None else \
        zopts("peer", [f"tcp/127.0.0.1:{connect}"], ["tcp/127.0.0.1:0"])
    with open_session(net) as s:
        handler = zenoh.handlers.RingChannel(1) if ring else zenoh.handlers.Callback(on)
        sub = s.declare_subscriber(key, handler)
        th = threading.Thread(target=drain, args=(sub,), daemon=True) if ring else None
        if th is not None:
            th.start()
        out.put("ready")
        deadline = time.monotonic() + 120
        while not done.wait(0.1) and time.monotonic() < deadline:
            if idle_s is not None and got and time.time() - got[-1][1] > idle_s:
                break
        sub.undeclare()
    if writer is not None:
        backlog.put(None)
        writer.join(timeout=60)
    out.put(got)


def raw_zenoh(payload: bytes, hz: float, seconds: float, burst: int, ring: bool = False) -> dict[str, Any]:
    """Latency at the sensor's rate, then throughput flat out, in a second (spawned) process; `ring`:
    the subscriber takes the samples from a RingChannel(1) in a thread (as the worker does), paced only."""
    import zenoh

    from unloc_stream.live.config import free_port, open_session

    ctx = mp.get_context("spawn")
    n_paced = max(5, int(seconds * hz))
    port = free_port()
    q = ctx.Queue()
    burst = 0 if ring else burst  # a ring of one drops samples flat out: latency only
    proc = ctx.Process(target=_raw_subscriber, args=(port, n_paced + burst, q, ring))
    proc.start()
    try:
        assert q.get(timeout=60) == "ready"
        with open_session(zopts("peer", [f"tcp/127.0.0.1:{port}"], ["tcp/127.0.0.1:0"])) as s:
            pub = s.declare_publisher("bench/raw", congestion_control=zenoh.CongestionControl.BLOCK)
            deadline = time.monotonic() + 10
            while not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.01)
            t0 = time.monotonic()
            for i in range(n_paced):
                delay = t0 + i / hz - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                pub.put(payload, timestamp=s.new_timestamp())
            for _ in range(burst):
                pub.put(payload, timestamp=s.new_timestamp())
            got = q.get(timeout=120)
            pub.undeclare()
    finally:
        proc.join(timeout=30)
        if proc.is_alive():
            proc.kill()
    lat = [g[0] for g in got]
    times = [g[1] for g in got]
    paced = np.asarray(lat[:n_paced])
    flat = times[n_paced:]
    span = (flat[-1] - times[n_paced - 1]) if len(flat) > 1 else float("nan")
    if not flat:
        return {"bytes": len(payload), "received": len(lat), "sent": n_paced,
                "p50_ms": float(np.percentile(paced, 50)), "p99_ms": float(np.percentile(paced, 99))}
    return {"bytes": len(payload), "received": len(lat), "sent": n_paced + burst,
            "p50_ms": float(np.percentile(paced, 50)), "p99_ms": float(np.percentile(paced, 99)),
            "msgs_per_s": len(flat) / span, "mb_per_s": len(flat) * len(payload) / span / 1e6}


def raw_six(data: dict[str, list[bytes]], seconds: float, hub_writes: Path | None = None) -> dict[str, Any]:
    """The six streams at their real rates through raw zenoh-python, in the pipeline's topology: one
    publishing process (a publisher per sensor, the replay's place), an idle subscriber that the
    others connect to (the recorder's place: the pipeline's hub; with `hub_writes` it appends every
    payload to that file) and a measuring callback subscriber that joins it (the worker's place)."""
    import zenoh

    from unloc_stream.live.config import free_port, open_session

    ctx = mp.get_context("spawn")
    events = drive_events(seconds)
    port = free_port()
    queues = [ctx.Queue(), ctx.Queue()]
    # [0] measures, in the worker's place; [1] is the idle hub, in the recorder's place.
    procs = [ctx.Process(target=_raw_subscriber,
                         args=(port, len(events), queues[0], False, "bench/six/*", port)),
             ctx.Process(target=_raw_subscriber, args=(port, len(events), queues[1], False, "bench/six/*"),
                         kwargs={"write_to": str(hub_writes) if hub_writes else None})]
    procs[1].start()
    try:
        assert queues[1].get(timeout=60) == "ready"
        procs[0].start()
        assert queues[0].get(timeout=60) == "ready"
        with open_session(zopts("peer", [f"tcp/127.0.0.1:{port}"], ["tcp/127.0.0.1:0"])) as s:
            pubs = {sensor: s.declare_publisher(f"bench/six/{sensor}",
                                                congestion_control=zenoh.CongestionControl.BLOCK)
                    for sensor in SENSORS}
            deadline = time.monotonic() + 10
            while not all(p.matching_status.matching for p in pubs.values()) and time.monotonic() < deadline:
                time.sleep(0.01)
            time.sleep(1.0)  # gossip links the publisher to the measuring subscriber directly
            steal = StealMeter()
            t0 = time.monotonic()
            for t, sensor, kind, i in events:
                delay = t0 + (t - T0) / 1e9 - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                pubs[sensor].put(data[kind][i % len(data[kind])], timestamp=s.new_timestamp())
            got = [q.get(timeout=120) for q in queues]
            stolen = steal.share()
            for p in pubs.values():
                p.undeclare()
    finally:
        for p in procs:
            p.join(timeout=30)
            if p.is_alive():
                p.kill()
    out: dict[str, Any] = {"sent": len(events), "received": len(got[0]), "idle_received": len(got[1]),
                           "steal": stolen}
    for sensor, (count, p50, p99) in sensor_latencies(got[0]).items():
        out[sensor] = {"received": count, "p50_ms": p50, "p99_ms": p99}
    return out


def sensor_latencies(
    got: list[tuple[float, float, str]],
) -> dict[str, tuple[int, float | None, float | None]]:
    """Per sensor, from a raw subscriber's (latency ms, arrival, key) samples: count, p50 and p99."""
    out = {}
    for sensor in SENSORS:
        lat = np.asarray([g[0] for g in got if g[2] == sensor])
        p50, p99 = (float(np.percentile(lat, q)) for q in (50, 99)) if lat.size else (None, None)
        out[sensor] = (int(lat.size), p50, p99)
    return out


# ----- 2./3. through the project's processes -----------------------------------------------------

def unloc(*args: str) -> list[str]:
    """`unloc ARGS` with this interpreter (and `--no-shm` when the benchmark runs with it)."""
    return [sys.executable, "-m", "unloc_stream", *args, *([] if _shm() else ["--no-shm"])]


def rss_mb(pid: int) -> float:
    """Resident set size of a process (MB) from /proc; NaN once it is gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return float("nan")
    for line in status.splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def cpu_s(pid: int) -> float | None:
    """User + system CPU seconds a process (all its threads) has used so far, from /proc; None once gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def cores_used(samples: list[tuple[float, dict[str, float]]]) -> dict[str, float]:
    """Per process, the cores it kept busy over the second half of a run (start-up left out)."""
    if not samples:
        return {}
    half = samples[-1][0] / 2
    out = {}
    for name in ("replay", "worker", "measurer", "recorder"):
        mine = [(t, c[name]) for t, c in samples if name in c and t >= half]
        if len(mine) > 1 and mine[-1][0] > mine[0][0]:
            out[name] = (mine[-1][1] - mine[0][1]) / (mine[-1][0] - mine[0][0])
    return out


def cores_line(res: dict[str, Any]) -> str:
    """`cores busy: replay 0.05, worker ...; host steal 1.0 %`: where the machine's cores went in a run."""
    parts = ", ".join(f"{name} {used:.2f}" for name, used in res["cores"].items())
    return (f"cores busy over the second half: {parts} (of {os.cpu_count()}; /proc, sampled every 0.5 s); "
            f"{steal_text(res.get('steal'))}")


def tiny_checkpoint(path: Path) -> Path:
    """A random-weight checkpoint of a very small preset with all six sensors (this bench is transport)."""
    import torch

    from unloc_core.checkpoint import save_checkpoint
    from unloc_core.config import preset
    from unloc_core.model import UnLoc
    from unloc_core.normalize import PoseNormalizer
    from unloc_stream.rig import default_sensors

    torch.manual_seed(0)
    cfg = preset("small", grid_size=(16, 12, 8), max_points=1024, image_size=32, radar_size=32, cb_channels=8,
                 cbd_channels=(8, 8, 8, 8), point_mlp=(8, 8), resnet_width=8, resnet_layers=(1, 1),
                 ft_channels=((8,), (8,), (8,)), feature_dim=16, num_slots=2, slot_iters=1,
                 slot_mlp_hidden=16, shared_fc=(16,), head_fc=(16,))
    # `lidar` is never streamed: a worker selecting only it receives without predicting.
    chosen = default_sensors().subset([*SENSORS, "lidar"])
    save_checkpoint(path, UnLoc(cfg, chosen), PoseNormalizer((0.0, 0.0, 0.0), 10.0), chosen)
    return path


def run_live(tmp: Path, drive: Path, ckpt: Path | None, topics: list[str], worker_sensors: str, tag: str,
             loop_s: float | None = None, record_compression: str | None = None,
             preload: bool = False, idle_priority: bool = False, pace: str | None = None) -> dict[str, Any]:
    """Recorder + worker + replay of `topics` on one loopback peer network: summaries and RSS samples.

    With `ckpt` None a raw callback subscriber takes the worker's place (part 3c): the same replay and
    recorder, so what it measures is their share of the worker's latency."""
    from unloc_stream.live.config import DEFAULT_HOST, free_port, port_is_free

    port = free_port()
    prefix = f"bench/{tag}"
    net = ["--prefix", prefix, "--mode", "peer"]
    joined = [*net, "--connect", f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0"]
    names = ("replay", "recorder") if ckpt is None else ("replay", "worker", "recorder")
    sums = {n: tmp / f"{tag}-{n}.json" for n in names}
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    log = open(tmp / f"{tag}.log", "wb")  # noqa: SIM115 - closed below
    priority = ["--idle-priority"] if idle_priority else []
    rec_cmd = unloc("record", str(tmp / f"recorded-{tag}.mcap"), "--quiet", "--name", "bench",
                    "--summary-json", str(sums["recorder"]), *net, "--listen", f"tcp/127.0.0.1:{port}",
                    *(["--compression", record_compression] if record_compression else []), *priority)
    procs: dict[str, Any] = {"recorder": subprocess.Popen(rec_cmd, env=env, stdout=log, stderr=log)}
    measurer, queue = None, None
    tokens = [f"{prefix}/recorder/bench"]
    if ckpt is None:
        deadline = time.monotonic() + 60
        while port_is_free(DEFAULT_HOST, port) and time.monotonic() < deadline:
            time.sleep(0.05)
        ctx = mp.get_context("spawn")
        queue = ctx.Queue()
        measurer = ctx.Process(target=_raw_subscriber,
                               args=(port, 10**9, queue, False, f"{prefix}/*", port, 3.0))
        measurer.start()
        assert queue.get(timeout=60) == "ready"
    else:
        worker_cmd = unloc("localize", "--model", str(ckpt), "--sensors", worker_sensors,
                           "--summary-json", str(sums["worker"]), *joined,
                           *(["--pace", pace] if pace else []))
        procs["worker"] = subprocess.Popen(worker_cmd, env=env, stdout=log, stderr=log)
        tokens.append(f"{prefix}/worker/worker")
    watched = measurer.pid if measurer is not None else procs["worker"].pid
    rss: list[tuple[float, float]] = []
    cpu: list[tuple[float, dict[str, float]]] = []
    got: list[tuple[float, float, str]] = []
    try:
        rep_cmd = unloc("replay", str(drive), "--quiet", "--topics", ",".join(topics),
                        "--wait-for", ",".join(tokens), "--wait-subscribers", "60",
                        "--summary-json", str(sums["replay"]), *joined,
                        *(["--loop"] if loop_s else []), *(["--preload"] if preload else []))
        procs["replay"] = subprocess.Popen(rep_cmd, env=env, stdout=log, stderr=log)
        steal = StealMeter()
        pids = {**{name: proc.pid for name, proc in procs.items()},
                **({"measurer": measurer.pid} if measurer is not None else {})}
        t0 = time.monotonic()
        while procs["replay"].poll() is None:
            rss.append((time.monotonic() - t0, rss_mb(watched)))
            used = {name: cpu_s(pid) for name, pid in pids.items()}
            cpu.append((time.monotonic() - t0, {name: c for name, c in used.items() if c is not None}))
            if loop_s and time.monotonic() - t0 > loop_s:
                procs["replay"].send_signal(signal.SIGINT)
                procs["replay"].wait(timeout=30)
            time.sleep(0.5)
        stolen = steal.share()
        time.sleep(2.0)
        if queue is not None:
            got = queue.get(timeout=60)
        for name in names[1:]:
            procs[name].send_signal(signal.SIGINT)
            procs[name].wait(timeout=60)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
        if measurer is not None:
            measurer.join(timeout=30)
            if measurer.is_alive():
                measurer.kill()
        log.close()
    missing = [n for n, p in sums.items() if not p.is_file()]
    if missing:
        tail = (tmp / f"{tag}.log").read_text(errors="replace")[-3000:]
        raise SystemExit(f"bench {tag}: {', '.join(missing)} wrote no summary; log:\n{tail}")
    out: dict[str, Any] = {n: json.loads(p.read_text()) for n, p in sums.items()}
    out["rss"] = rss
    out["cores"] = cores_used(cpu)
    out["steal"] = stolen
    if ckpt is None:
        out["measured"] = {sensor: {"received": count, "p50": p50, "p99": p99}
                           for sensor, (count, p50, p99) in sensor_latencies(got).items()}
    return out


def against(through: dict[str, Any], report: dict[str, Any], sensor: str) -> str:
    """`(p50 / p99 as multiples of the raw six-stream figures)`: of 1c, and of 1d when it ran."""
    out = []
    for part, key in (("1c", "raw_six"), ("1d", "raw_six_writing")):
        raw = report.get(key, {}).get(sensor, {})
        if through.get("p50") and raw.get("p50_ms"):
            p50, p99 = through["p50"] / raw["p50_ms"], through["p99"] / raw["p99_ms"]
            out.append(f"{p50:.2f}x / {p99:.2f}x {part}")
    return f"({'; '.join(out)})" if out else ""


def main() -> int:
    """Run the chosen parts (all by default) and print (and optionally save) the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0,
                    help="length of each six-sensor run (a 10 s drive, looped)")
    ap.add_argument("--raw-seconds", type=float, default=3.0, help="paced part of each raw measurement")
    ap.add_argument("--raw-six-seconds", type=float, default=10.0,
                    help="length of the raw six-stream run (1c)")
    ap.add_argument("--burst", type=int, default=60, help="messages of each raw throughput burst")
    ap.add_argument("--json", default=None, help="write all figures here")
    ap.add_argument("--no-shm", action="store_true",
                    help="every session (raw and the project's) without Zenoh's shared-memory transport")
    ap.add_argument("--replay-preload", action="store_true",
                    help="parts 3a-3c: the replay reads the drive into memory first (unloc replay --preload)")
    ap.add_argument("--record-compression", choices=("zstd", "lz4", "none"), default=None,
                    help="the recorder's chunk compression (default: unloc record's)")
    ap.add_argument("--idle-priority", action="store_true",
                    help="parts 3a-3c: the recorder writes at idle CPU priority (record --idle-priority)")
    ap.add_argument("--worker-pace", default=None, metavar="SENSOR",
                    help="part 3b: the worker's pacing sensor (unloc localize --pace; default: the fastest)")
    ap.add_argument("--hogs", type=int, default=0, metavar="N",
                    help="N busy-looping processes at normal priority for the whole run (a loaded host)")
    ap.add_argument("--parts", default=",".join(PARTS), metavar="LIST",
                    help=f"the parts to run, comma-separated (default: all of {','.join(PARTS)}; "
                         "1b and 2 run 1 as well, for their ratios)")
    args = ap.parse_args()
    parts = set(args.parts.split(","))
    if not parts <= set(PARTS):
        unknown = ", ".join(sorted(parts - set(PARTS)))
        ap.error(f"--parts: unknown part(s) {unknown} (known: {', '.join(PARTS)})")
    if args.no_shm:
        os.environ[NO_SHM_ENV] = "1"
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(max(0, args.hogs))]
    try:
        return run_parts(args, parts)
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()


def run_parts(args: argparse.Namespace, parts: set[str]) -> int:
    """The chosen parts, in order; the figures printed (and saved with --json)."""
    data = payloads()
    report: dict[str, Any] = {"raw": {}, "through": {}, "six": {}}
    if parts & {"1", "1b", "2"}:
        part_1(args, data, report)
    if "1b" in parts:
        part_1b(args, data, report)
    report["raw_six"] = part_1c(args, data) if "1c" in parts else {}
    if "1d" in parts:
        report["raw_six_writing"] = part_1d(args, data, report["raw_six"])
    if not parts & {"2", "3a", "3c", "3b"}:
        return _save(args, report)
    with tempfile.TemporaryDirectory(prefix="unloc-bench-") as tmpdir:
        tmp = Path(tmpdir)
        ckpt = tiny_checkpoint(tmp / "tiny.pt")
        drive = tmp / "six.mcap"
        report["counts"] = write_drive(drive, min(args.seconds, 10.0), data)
        if "2" in parts:
            part_2(args, data, report, tmp, ckpt)
        topics = [f"/{s}" for s in SENSORS]
        live = {"loop_s": args.seconds, "record_compression": args.record_compression,
                "preload": args.replay_preload, "idle_priority": args.idle_priority}
        if "3a" in parts:
            part_3a(args, report, run_live(tmp, drive, ckpt, topics, "lidar", "six-receive", **live))
        if "3c" in parts:
            part_3c(args, report, run_live(tmp, drive, None, topics, "", "six-raw", **live))
        if "3b" in parts:
            part_3b(args, report, run_live(tmp, drive, ckpt, topics, ",".join(SENSORS), "six",
                                           pace=args.worker_pace, **live))
    return _save(args, report)


def _save(args: argparse.Namespace, report: dict[str, Any]) -> int:
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


def part_1(args: argparse.Namespace, data: dict[str, list[bytes]], report: dict[str, Any]) -> None:
    """Raw put -> callback for each payload size: latency paced, throughput flat out."""
    print("1. raw zenoh-python put -> callback (two processes, loopback, BLOCK)")
    for kind, (_sensor, hz) in KINDS.items():
        r = raw_zenoh(data[kind][0], hz, args.raw_seconds, args.burst)
        report["raw"][kind] = r
        print(f"  {kind:7s} {r['bytes'] / 1e6:6.3f} MB at {hz:4.1f} Hz: p50 {r['p50_ms']:6.2f} ms  "
              f"p99 {r['p99_ms']:6.2f} ms  flat out {r['msgs_per_s']:7.1f} msg/s {r['mb_per_s']:7.1f} MB/s  "
              f"received {r['received']}/{r['sent']}")


def part_1b(args: argparse.Namespace, data: dict[str, list[bytes]], report: dict[str, Any]) -> None:
    """Raw put -> RingChannel(1) -> receiver thread, against part 1's callback."""
    print("1b. raw zenoh-python put -> RingChannel(1) -> receiver thread (the worker's hand-off)")
    report["raw_ring"] = {}
    for kind, (_sensor, hz) in KINDS.items():
        r = raw_zenoh(data[kind][0], hz, args.raw_seconds, 0, ring=True)
        report["raw_ring"][kind] = r
        raw = report["raw"][kind]
        print(f"  {kind:7s} {r['bytes'] / 1e6:6.3f} MB at {hz:4.1f} Hz: p50 {r['p50_ms']:6.2f} ms  "
              f"p99 {r['p99_ms']:6.2f} ms  ({r['p50_ms'] / raw['p50_ms']:.2f}x callback p50)  "
              f"received {r['received']}/{r['sent']}")


def part_1c(args: argparse.Namespace, data: dict[str, list[bytes]]) -> dict[str, Any]:
    """The six streams through raw Zenoh in the pipeline's topology: part 3's baseline."""
    print(f"1c. raw zenoh-python, the six streams at their real rates for {args.raw_six_seconds:g} s "
          "(one publishing process, an idle subscriber as the hub, a measuring one that joins it)")
    six_raw = raw_six(data, args.raw_six_seconds)
    _print_raw_six(six_raw, "idle subscriber")
    return six_raw


def _print_raw_six(res: dict[str, Any], hub: str, base: dict[str, Any] | None = None) -> None:
    """Per sensor count, p50 and p99 of a raw six-stream run (and their multiples of `base`'s, 1c)."""
    for sensor in SENSORS:
        r, b = res[sensor], (base or {}).get(sensor, {})
        ratio = (f"  ({r['p50_ms'] / b['p50_ms']:.2f}x / {r['p99_ms'] / b['p99_ms']:.2f}x 1c)"
                 if b.get("p50_ms") and r["p50_ms"] else "")
        print(f"  {sensor:15s} received {r['received']:4d}  p50 {r['p50_ms']:6.2f} ms  "
              f"p99 {r['p99_ms']:7.2f} ms{ratio}")
    print(f"  received {res['received']}/{res['sent']} ({hub} {res['idle_received']}); "
          f"{steal_text(res['steal'])}")


def part_1d(args: argparse.Namespace, data: dict[str, list[bytes]], quiet: dict[str, Any]) -> dict[str, Any]:
    """1c with the hub writing every payload to a file: the floor that recording sets on this machine."""
    print(f"1d. the same for {args.raw_six_seconds:g} s, the hub appending every payload to a file "
          "(a thread; the least a recorder does)")
    with tempfile.TemporaryDirectory(prefix="unloc-bench-") as tmpdir:
        out = Path(tmpdir) / "hub.bin"
        writing = raw_six(data, args.raw_six_seconds, hub_writes=out)
    _print_raw_six(writing, "writing hub", quiet)
    return writing


def part_2(args: argparse.Namespace, data: dict[str, list[bytes]], report: dict[str, Any], tmp: Path,
           ckpt: Path) -> None:
    """Each payload size alone through replay -> worker receive and -> recorder write."""
    print(f"2. through unloc replay -> worker receive / -> recorder write ({args.raw_seconds:g} s each)")
    short = tmp / "short.mcap"
    write_drive(short, args.raw_seconds, data)
    for kind, (sensor, _hz) in KINDS.items():
        res = run_live(tmp, short, ckpt, [f"/{sensor}"], "lidar", f"one-{kind}",
                       record_compression=args.record_compression)
        w = res["worker"]["transport_ms"][sensor]
        rec = res["recorder"]["latency_ms"]
        raw = report["raw"][kind]
        report["through"][kind] = {"worker": w, "recorder": rec}
        print(f"  {kind:7s} worker receive p50 {w['p50']:6.2f} ms p99 {w['p99']:6.2f} ms "
              f"({w['p50'] / raw['p50_ms']:.2f}x / {w['p99'] / raw['p99_ms']:.2f}x raw); "
              f"recorder write p50 {rec['p50']:6.2f} ms p99 {rec['p99']:6.2f} ms")


def _received(res: dict[str, Any], sensor: str) -> tuple[int, int, int, dict[str, Any]]:
    """Frames the replay sent, the worker received and replaced unseen in its rings, and its receive
    latency figures. Frames sent before the worker's first one are not among the replaced: the replay
    starts once the worker is up, so they count as lost."""
    tr = res["worker"]["transport_ms"].get(sensor, {})
    return (res["replay"]["per_topic"].get(f"/{sensor}", 0),
            res["worker"]["sensors"].get(sensor, {}).get("frames_in", 0), tr.get("ring_skipped", 0), tr)


def part_3a(args: argparse.Namespace, report: dict[str, Any], quiet: dict[str, Any]) -> None:
    """The six streams, the worker only receiving."""
    print(f"3a. all six sensors at their real rates for {args.seconds:g} s, the worker only receiving")
    report["six_receive_only"] = {}
    for sensor in SENSORS:
        sent, received, skipped, tr = _received(quiet, sensor)
        report["six_receive_only"][sensor] = {"sent": sent, "received": received,
                                              "skipped": skipped, "p50_ms": tr.get("p50"),
                                              "p99_ms": tr.get("p99")}
        print(f"  {sensor:15s} sent {sent:4d} received {received:4d} (replaced unseen "
              f"{skipped:3d})  receive p50 {tr.get('p50', float('nan')):6.2f} ms "
              f"p99 {tr.get('p99', float('nan')):7.2f} ms  {against(tr, report, sensor)}")
    qrec = quiet["recorder"]["latency_ms"]
    print(f"  recorder write p50 {qrec['p50']:.2f} ms p99 {qrec['p99']:.2f} ms, "
          f"{quiet['recorder']['messages']} messages")
    print(f"  {cores_line(quiet)}")
    report["six_receive_only_cores"] = quiet["cores"]
    report["six_receive_only_steal"] = quiet["steal"]


def part_3c(args: argparse.Namespace, report: dict[str, Any], stand_in: dict[str, Any]) -> None:
    """The same replay and recorder, a raw callback subscriber in the worker's place."""
    print(f"3c. the same replay and recorder for {args.seconds:g} s, a raw callback subscriber in the "
          "worker's place (their share of 3a)")
    report["six_raw_subscriber"] = {**stand_in["measured"], "steal": stand_in["steal"]}
    for sensor in SENSORS:
        m = stand_in["measured"][sensor]
        mine = report.get("six_receive_only", {}).get(sensor, {})
        worker_share = (f"3a / 3c {mine['p50_ms'] / m['p50']:.2f}x / {mine['p99_ms'] / m['p99']:.2f}x"
                        if m["p50"] and mine.get("p50_ms") else "")
        print(f"  {sensor:15s} received {m['received']:4d}  p50 {m['p50'] or float('nan'):6.2f} ms "
              f"p99 {m['p99'] or float('nan'):7.2f} ms  {against(m, report, sensor)}  "
              f"{worker_share}")
    print(f"  {cores_line(stand_in)}")


def part_3b(args: argparse.Namespace, report: dict[str, Any], res: dict[str, Any]) -> None:
    """The six streams, the worker predicting from all of them: losses, latency, RSS over time."""
    print(f"3b. all six sensors at their real rates for {args.seconds:g} s, the worker predicting")
    worker, rec = res["worker"], res["recorder"]
    six: dict[str, Any] = {"sensors": {}, "estimates": worker["estimates_published"],
                           "worker_latency_ms": worker["latency_ms"],
                           "recorder_latency_ms": rec["latency_ms"]}
    for sensor in SENSORS:
        sent, received, skipped, tr = _received(res, sensor)
        lost = sent - received - skipped
        recorded = rec["per_topic"].get(f"/{sensor}", 0)
        # Of the lost, those sent before the worker's first frame of the sensor.
        early = min(lost, tr.get("before_first", 0))
        six["sensors"][sensor] = {"sent": sent, "received": received,
                                  "skipped": skipped, "lost": lost, "lost_before_first": early,
                                  "recorded": recorded, "p50_ms": tr.get("p50"), "p99_ms": tr.get("p99")}
        p50, p99 = tr.get("p50", float("nan")), tr.get("p99", float("nan"))
        at_start = f" ({early} before its first)" if lost else ""
        print(f"  {sensor:15s} sent {sent:4d} worker got {received:4d} "
              f"(replaced unseen {skipped:3d}, lost {lost:3d}{at_start}) recorded {recorded:4d}/{sent}  "
              f"receive p50 {p50:6.2f} ms p99 {p99:7.2f} ms  "
              f"{against(tr, report, sensor)}")
    # RSS grows while torch warms up on the first full-size frames; judge the second half of the run.
    rss_all = [m for _t, m in res["rss"]]
    half = [(t, m) for t, m in res["rss"] if t >= res["rss"][-1][0] / 2] if res["rss"] else []
    slope = float(np.polyfit([t for t, _ in half], [m for _, m in half], 1)[0]) * 60 if len(half) > 2 \
        else float("nan")
    rss = [m for _, m in half] or rss_all
    six["rss_mb"] = {"first": rss_all[0], "half": rss[0], "last": rss[-1], "max": max(rss_all),
                     "slope_second_half_mb_per_min": slope, "samples": res["rss"]}
    lat = worker["latency_ms"]
    print(f"  estimates {worker['estimates_published']}, frame -> estimate p50 {lat['p50']:.1f} ms "
          f"p95 {lat['p95']:.1f} ms; recorder write p50 {rec['latency_ms']['p50']:.2f} ms "
          f"p99 {rec['latency_ms']['p99']:.2f} ms")
    print(f"  recorder writing at {rec.get('writer', 'normal priority')}, at most "
          f"{rec.get('max_waiting', 0)} messages waiting")
    print(f"  worker RSS {rss_all[0]:.0f} MB at start, {rss[0]:.0f} -> {rss[-1]:.0f} MB over the "
          f"second half (max {max(rss_all):.0f}, slope {slope:+.1f} MB/min)")
    print(f"  {cores_line(res)}")
    six["cores"], six["steal"] = res["cores"], res["steal"]
    report["six"] = six


if __name__ == "__main__":
    sys.exit(main())
