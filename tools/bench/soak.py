"""Soak the live path under faults: recorder, worker and a looping replay of the six sensor streams at
their real rates for --minutes, while this process

* stops the recorder (SIGSTOP) for --stall-s once a cycle (--cycle-s), and continues it;
* kills the replay (SIGKILL) once a cycle and starts a new one a second later;
* puts garbage on every sensor key (no attachment, attachments out of range, payloads that are no
  message, a wrong encoding, and valid attachments with undecodable bytes) at --garbage-hz per key;
* floods the worker's queryables with control requests (status, get, a set to the same sensors, and
  malformed requests) from --flood-threads threads, as fast as they are answered.

An independent tap in this process follows each publisher's count, so `sent` is what the replays
published (each replay process a session of its own). At the end it prints, per sensor, frames sent,
recorded and lost with the reason the recorder gives (gaps in the publishers' counts, its queue limit,
or none given: in flight when a replay was killed), the worker's restarts (it must never need one) and
the RSS of the three processes over time (flat: within 5 % over the second half).

Payloads are real messages at --scale of the real sizes (1.0: HDL-32E scans of 34,560 points, 1024 x
1024 Bayer images; the radar is the real Navtech PNG at any scale), so that a recording of 10 minutes
fits on a disk (at 0.1 it is about 9 MB/s); the worker uses a tiny random-weight checkpoint.

`.venv/bin/python tools/bench/soak.py [--minutes 10] [--scale 0.1] [--json out.json]`; not part of the
test suite.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from tools.bench.pipeline import SENSORS, T0, drive_events, rss_mb, tiny_checkpoint  # noqa: E402
from tools.fixtures.realdata import REALDATA  # noqa: E402

PREFIX = "soak/car"
WORKER = "soak"


def payloads(scale: float) -> dict[str, list[bytes]]:
    """A few distinct messages of each kind at `scale` of the real sizes (the radar PNGs are real)."""
    from unloc_stream.mcap import foxglove_msgs as fm
    rng = np.random.default_rng(0)
    n = max(64, int(32 * 1080 * scale))
    side = max(16, int(1024 * scale ** 0.5) // 2 * 2)
    out: dict[str, list[bytes]] = {"lidar": [], "camera": [], "radar": []}
    for i in range(3):
        pts = np.zeros(n, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2"),
                           ("time", "<f4")])
        az = np.linspace(-np.pi, np.pi, n)
        r = 5 + 40 * rng.random(n)
        pts["x"], pts["y"], pts["z"] = r * np.cos(az), r * np.sin(az), rng.normal(-1, 1, n)
        pts["intensity"], pts["ring"] = rng.random(n), np.arange(n) % 32
        out["lidar"].append(fm.point_cloud(pts, T0 + i, "velodyne_left").SerializeToString())
        img = rng.integers(0, 255, (side, side), dtype=np.uint8)
        out["camera"].append(fm.raw_image(img, "bayer_rggb8", T0 + i, "mono_left").SerializeToString())
    for png in sorted((REALDATA / "oxford-radar").glob("*.png"))[:3]:
        out["radar"].append(fm.compressed_image(png.read_bytes(), "png", T0, "radar").SerializeToString())
    if not out["radar"]:
        raise SystemExit(f"soak: no Navtech PNGs in {REALDATA / 'oxford-radar'}")
    return out


def write_drive(path: Path, seconds: float, data: dict[str, list[bytes]]) -> None:
    """The six sensor streams at their real rates for `seconds` (the replay loops it)."""
    from unloc_stream.mcap import foxglove_msgs as fm
    from unloc_stream.mcap.writer import McapWriter

    schema = {"lidar": fm.POINT_CLOUD, "camera": fm.RAW_IMAGE, "radar": fm.COMPRESSED_IMAGE}
    with McapWriter(path, compression="none") as w:
        for t, sensor, kind, i in drive_events(seconds):
            name = schema[kind]
            w.write_raw(f"/{sensor}", name, "protobuf", "protobuf", fm.schema_data(name),
                        data[kind][i % len(data[kind])], t, t, i + 1)


NO_SHM: list[str] = []


def unloc(*args: str) -> list[str]:
    """`unloc ARGS` with this interpreter (and --no-shm when the soak runs without shared memory)."""
    return [sys.executable, "-m", "unloc_stream", *args, *NO_SHM]


class Tap:
    """Follows every publisher's count on the sensor keys: the most each session (a replay) reached."""

    def __init__(self, session: Any) -> None:
        import zenoh

        from unloc_stream.live.wire import WireTimes, sample_source

        self._unpack, self._source = WireTimes.unpack, sample_source
        self.top: dict[tuple[str, str], int] = {}
        self._lock = threading.Lock()
        self._subs = [session.declare_subscriber(f"{PREFIX}/{s}", zenoh.handlers.Callback(self._on))
                      for s in SENSORS]
        self.garbage_source: str | None = None

    def _on(self, sample: Any) -> None:
        try:
            att = sample.attachment
            times = self._unpack(att.to_bytes() if att is not None else None)
        except ValueError:
            return
        source = self._source(sample)
        if times.count is None or source is None or source == self.garbage_source:
            return
        key = (times.topic, source)
        with self._lock:
            self.top[key] = max(self.top.get(key, 0), times.count)

    def sent(self) -> dict[str, int]:
        """Per topic: what all the replays published (the sum of each session's highest count)."""
        out: dict[str, int] = defaultdict(int)
        with self._lock:
            for (topic, _source), top in self.top.items():
                out[topic] += top
        return dict(out)

    def close(self) -> None:
        """Undeclare the subscribers."""
        for sub in self._subs:
            sub.undeclare()


class Garbage(threading.Thread):
    """Puts garbage on every sensor key; counts what it sent that a recorder writes (valid attachment
    and the topic's own encoding: bytes the recorder keeps unchanged by design)."""

    def __init__(self, session: Any, hz: float, stop: threading.Event) -> None:
        super().__init__(name="garbage", daemon=True)
        self.session, self.hz, self.stop = session, hz, stop
        self.sent = 0
        self.recordable: dict[str, int] = defaultdict(int)

    def run(self) -> None:
        import msgpack

        from unloc_stream.live.wire import WireTimes

        rng = random.Random(1)
        encodings = {"lidar": "application/protobuf;foxglove.PointCloud",
                     "camera": "application/protobuf;foxglove.RawImage",
                     "radar": "application/protobuf;foxglove.CompressedImage"}
        count = 0
        period = 1.0 / self.hz
        while not self.stop.wait(period):
            for sensor, (_hz, kind) in SENSORS.items():
                key, topic = f"{PREFIX}/{sensor}", f"/{sensor}"
                count += 1
                junk = rng.randbytes(rng.randint(0, 4096))
                case = (count // len(SENSORS)) % 5
                if case == 0:
                    self.session.put(key, junk)
                elif case == 1:
                    bad = {"log_time": float("inf"), "topic": topic, "count": 2**64 - 1}
                    self.session.put(key, junk, attachment=msgpack.packb(bad), encoding=encodings[kind])
                elif case == 2:
                    self.session.put(key, junk, attachment=rng.randbytes(40), encoding=encodings[kind])
                elif case == 3:
                    # No count: a dropped garbage sample is no gap, so the recorder's losses are the replays'.
                    times = WireTimes(T0 + count, T0 + count, 0, topic).pack()
                    self.session.put(key, junk, attachment=times, encoding="zenoh/bytes",
                                     timestamp=self.session.new_timestamp())
                else:
                    times = WireTimes(T0 + count, T0 + count, 0, topic).pack()
                    self.session.put(key, junk, attachment=times, encoding=encodings[kind],
                                     timestamp=self.session.new_timestamp())
                    self.recordable[topic] += 1
                self.sent += 1


class Flood(threading.Thread):
    """Control requests to the worker's queryables as fast as they are answered."""

    def __init__(self, session: Any, stop: threading.Event, seed: int) -> None:
        super().__init__(name=f"flood-{seed}", daemon=True)
        self.session, self.stop, self.seed = session, stop, seed
        self.asked = 0
        self.answered = 0
        self.latency_ms: list[float] = []

    def run(self) -> None:
        import msgpack

        from unloc_stream.live.worker import sensors_key, status_key

        rng = random.Random(self.seed)
        requests = [
            (status_key(PREFIX, WORKER), msgpack.packb({"op": "status"})),
            (sensors_key(PREFIX, WORKER), msgpack.packb({"op": "get"})),
            (sensors_key(PREFIX, WORKER), msgpack.packb({"op": "set", "sensors": list(SENSORS)})),
            (sensors_key(PREFIX, WORKER), msgpack.packb({"op": "set", "sensors": ["X9"] * 500})),
            (sensors_key(PREFIX, WORKER), b"\xc1\xff garbage"),
            (sensors_key(PREFIX, WORKER), msgpack.packb([1, {"op": 5}])),
            (status_key(PREFIX, WORKER), rng.randbytes(70_000)),
        ]
        while not self.stop.is_set():
            key, payload = requests[rng.randrange(len(requests))]
            t = time.perf_counter()
            self.asked += 1
            try:
                for reply in self.session.get(key, payload=payload, timeout=2.0):
                    if reply.ok is not None:
                        self.answered += 1
                        self.latency_ms.append((time.perf_counter() - t) * 1e3)
                        break
            except Exception:
                time.sleep(0.05)


def flat(samples: list[tuple[float, float]], since: float) -> tuple[float, float, float]:
    """(min, max, growth) of the RSS samples taken at or after `since` seconds; growth is the median of
    the last half of them over the median of the first half, less 1 (a trend, not the chunk buffers'
    and the stalls' ups and downs)."""
    values = [v for t, v in samples if t >= since and v == v]
    if len(values) < 2:
        return float("nan"), float("nan"), float("nan")
    half = len(values) // 2
    return min(values), max(values), float(np.median(values[half:]) / np.median(values[:half]) - 1.0)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=10.0, help="how long the soak runs")
    parser.add_argument("--scale", type=float, default=0.1, help="payload size as a share of the real one")
    parser.add_argument("--drive-s", type=float, default=20.0, help="seconds of drive the replay loops")
    parser.add_argument("--cycle-s", type=float, default=60.0, help="one recorder stall and one replay kill "
                                                                    "per cycle")
    parser.add_argument("--stall-s", type=float, default=8.0, help="how long the recorder is stopped")
    parser.add_argument("--garbage-hz", type=float, default=5.0, help="garbage samples per second and key")
    parser.add_argument("--flood-threads", type=int, default=2, help="threads sending control requests")
    parser.add_argument("--no-shm", action="store_true", help="every process without Zenoh's shared memory")
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    parser.add_argument("--keep", type=Path, default=None, metavar="DIR",
                        help="keep the recording and the logs in DIR (default: a temporary folder, removed)")
    args = parser.parse_args()
    if args.no_shm:
        NO_SHM.append("--no-shm")
    if args.keep is not None:
        args.keep.mkdir(parents=True, exist_ok=True)
        return run(args, args.keep)
    with tempfile.TemporaryDirectory(prefix="unloc-soak-") as tmp:
        return run(args, Path(tmp))


def run(args: argparse.Namespace, tmp: Path) -> int:
    from unloc_stream.live.config import ZenohOptions, free_port, open_session
    from unloc_stream.live.recorder import recorder_token_key
    from unloc_stream.live.worker import status_key, worker_token_key

    print(f"soak: writing a {args.drive_s:g} s drive at {args.scale:g} of the real sizes", flush=True)
    drive = tmp / "drive.mcap"
    write_drive(drive, args.drive_s, payloads(args.scale))
    ckpt = tiny_checkpoint(tmp / "tiny.pt")
    port = free_port()
    hub = f"tcp/127.0.0.1:{port}"
    joined = ["--prefix", PREFIX, "--connect", hub, "--listen", "tcp/127.0.0.1:0"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    logs = {name: open(tmp / f"{name}.log", "ab") for name in ("recorder", "worker", "replay")}  # noqa: SIM115
    sums = {name: tmp / f"{name}.json" for name in ("recorder", "worker")}
    out = tmp / "soak.mcap"

    def start(name: str, cmd: list[str]) -> subprocess.Popen:
        return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=logs[name])

    procs: dict[str, subprocess.Popen] = {}
    record_cmd = unloc("record", str(out), "--quiet", "--name", "soak", "--summary-json",
                       str(sums["recorder"]), "--prefix", PREFIX, "--listen", hub)
    worker_cmd = unloc("localize", "--model", str(ckpt), "--name", WORKER, "--threads", "1",
                       "--summary-json", str(sums["worker"]), *joined)
    procs["recorder"] = start("recorder", record_cmd)
    procs["worker"] = start("worker", worker_cmd)
    worker_pid = procs["worker"].pid
    tokens = [recorder_token_key(PREFIX, "soak"), worker_token_key(PREFIX, WORKER)]
    replay_cmd = unloc("replay", str(drive), "--loop", "--preload", "--quiet", "--wait-for", *tokens,
                       "--wait-subscribers", "60", *joined)
    stop = threading.Event()
    session = open_session(ZenohOptions("peer", [hub], ["tcp/127.0.0.1:0"], prefix=PREFIX, shm=not NO_SHM))
    tap = garbage = None
    floods: list[Flood] = []
    rss: dict[str, list[tuple[float, float]]] = {"worker": [], "recorder": [], "replay": []}
    events: list[str] = []
    restarts = 0
    try:
        deadline = time.monotonic() + 120
        while not all(any(r.ok is not None for r in session.liveliness().get(k, timeout=0.5))
                      for k in tokens):
            if time.monotonic() > deadline:
                raise SystemExit("soak: the recorder or the worker did not come up within 120 s")
        tap = Tap(session)
        tap.garbage_source = str(session.zid())
        procs["replay"] = start("replay", replay_cmd)
        time.sleep(3.0)
        garbage = Garbage(session, args.garbage_hz, stop)
        if args.garbage_hz > 0:
            garbage.start()
        floods = [Flood(session, stop, seed) for seed in range(args.flood_threads)]
        for f in floods:
            f.start()
        t0 = time.monotonic()
        replay_since = -3.0
        total = args.minutes * 60.0
        next_line, stalled_at, killed_at = 60.0, None, None
        cycle = 0
        while (now := time.monotonic() - t0) < total:
            phase = now - cycle * args.cycle_s
            if stalled_at is None and phase >= 0.25 * args.cycle_s and now + args.stall_s < total - 5:
                procs["recorder"].send_signal(signal.SIGSTOP)
                stalled_at = now
                events.append(f"{now:6.1f} s: recorder stopped (SIGSTOP) for {args.stall_s:g} s")
            if stalled_at is not None and stalled_at >= 0 and now - stalled_at >= args.stall_s:
                procs["recorder"].send_signal(signal.SIGCONT)
                events.append(f"{now:6.1f} s: recorder continued")
                stalled_at = -1.0
            if killed_at is None and phase >= 0.75 * args.cycle_s and now < total - 10:
                procs["replay"].kill()
                procs["replay"].wait(timeout=30)
                killed_at = now
                events.append(f"{now:6.1f} s: replay killed (SIGKILL)")
            if killed_at is not None and killed_at >= 0 and now - killed_at >= 1.0:
                procs["replay"] = start("replay", replay_cmd)
                replay_since = now
                events.append(f"{now:6.1f} s: replay started again")
                killed_at = -1.0
            if phase >= args.cycle_s:
                cycle += 1
                stalled_at = killed_at = None
            if procs["worker"].poll() is not None:  # must not happen: counted, and started again
                restarts += 1
                events.append(f"{now:6.1f} s: the worker exited with {procs['worker'].returncode}; restarted")
                procs["worker"] = start("worker", worker_cmd)
            for name in rss:
                if name != "replay" or now - replay_since > 10.0:  # not while a new replay loads its drive
                    rss[name].append((now, rss_mb(procs[name].pid)))
            if now >= next_line:
                print(f"soak: {now / 60:4.1f} min: RSS worker {rss['worker'][-1][1]:.0f} MB, recorder "
                      f"{rss['recorder'][-1][1]:.0f} MB; {garbage.sent} garbage samples, "
                      f"{sum(f.answered for f in floods)} control replies", flush=True)
                next_line += 60.0
            time.sleep(1.0)
        procs["replay"].send_signal(signal.SIGINT)
        procs["replay"].wait(timeout=60)
        stop.set()
        for f in floods:
            f.join(timeout=10)
        if garbage.is_alive():
            garbage.join(timeout=10)
        time.sleep(2.0)
        status = None
        for reply in session.get(status_key(PREFIX, WORKER), timeout=3.0):
            if reply.ok is not None:
                import msgpack

                status = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
        for name in ("worker", "recorder"):
            procs[name].send_signal(signal.SIGINT)
            procs[name].wait(timeout=120)
        wall = time.monotonic() - t0
    finally:
        stop.set()
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
        if tap is not None:
            tap.close()
        session.close()
        for f in logs.values():
            f.close()
    for name, path in sums.items():
        if not path.is_file():
            tail = (tmp / f"{name}.log").read_text(errors="replace")[-3000:]
            raise SystemExit(f"soak: the {name} wrote no summary; its log ends:\n{tail}")
    rec = json.loads(sums["recorder"].read_text())
    worker = json.loads(sums["worker"].read_text())
    sent = tap.sent()
    figures: dict[str, Any] = {"minutes": round(wall / 60, 2), "scale": args.scale, "events": events,
                               "worker_restarts": restarts,
                               "worker_pid_kept": procs["worker"].pid == worker_pid,
                               "sensors": {}, "garbage_sent": garbage.sent,
                               "control": {"asked": sum(f.asked for f in floods),
                                           "answered": sum(f.answered for f in floods)}}
    lat = [v for f in floods for v in f.latency_ms]
    if lat:
        figures["control"]["p50_ms"] = round(float(np.percentile(lat, 50)), 2)
        figures["control"]["p99_ms"] = round(float(np.percentile(lat, 99)), 2)
    print(f"soak: {wall / 60:.1f} min of six sensor streams at their real rates ({args.scale:g} of the real "
          f"sizes); {len(events)} faults:")
    for line in events:
        print(f"  {line}")
    print(f"  {'sensor':15s} {'sent':>7s} {'recorded':>9s} {'lost: count gaps':>17s} {'queue full':>11s} "
          f"{'no reason':>10s}   worker: in, bad")
    for sensor in SENSORS:
        topic = f"/{sensor}"
        n_sent = sent.get(topic, 0)
        written = rec["per_topic"].get(topic, 0) - garbage.recordable.get(topic, 0)
        gaps = rec.get("lost", {}).get(topic, 0)
        full = rec.get("dropped_queue_full", {}).get(topic, 0)
        unexplained = n_sent - written - gaps - full
        st = worker["sensors"].get(sensor, {})
        figures["sensors"][sensor] = {"sent": n_sent, "recorded": written, "lost_count_gaps": gaps,
                                      "lost_queue_full": full, "lost_no_reason": unexplained,
                                      "worker_frames_in": st.get("frames_in"),
                                      "worker_bad": st.get("bad_payloads")}
        print(f"  {sensor:15s} {n_sent:7d} {written:9d} {gaps:17d} {full:11d} {unexplained:10d}   "
              f"{st.get('frames_in', 0)}, {st.get('bad_payloads', 0)}")
    half = wall / 2
    print(f"  worker restarts: {restarts} (the same process throughout: {figures['worker_pid_kept']}); "
          f"estimates {worker.get('estimates_published')}; garbage samples {garbage.sent}, recorder refused "
          f"{rec.get('bad_attachments', 0)} attachments and {rec.get('schema_mismatch', 0)} encodings")
    c = figures["control"]
    print(f"  control requests: {c['asked']} asked, {c['answered']} answered"
          + (f", p50 {c['p50_ms']} ms, p99 {c['p99_ms']} ms" if lat else ""))
    figures["rss"] = {}
    for name, samples in rss.items():
        lo, hi, spread = flat(samples, half)
        quarters = [samples[min(len(samples) - 1, int(len(samples) * q))][1] for q in (0.0, 0.25, 0.5, 0.75)]
        quarters.append(samples[-1][1])
        figures["rss"][name] = {"at_quarters_mb": [round(v, 1) for v in quarters],
                                "series": [(round(t, 1), round(v, 1)) for t, v in samples],
                                "second_half_min_mb": round(lo, 1), "second_half_max_mb": round(hi, 1),
                                "second_half_growth": round(spread, 4)}
        print(f"  RSS {name:8s} at 0, 1/4, 1/2, 3/4, end: {', '.join(f'{v:.0f}' for v in quarters)} MB; "
              f"second half {lo:.0f}-{hi:.0f} MB, its last quarter {spread * 100:+.1f} % on the one before")
    if status is not None:
        figures["worker_state_at_end"] = status.get("state")
    ok = restarts == 0 and all(figures["rss"][n]["second_half_growth"] <= 0.05
                               for n in ("worker", "recorder"))
    figures["ok"] = ok
    print(f"  {'PASS' if ok else 'FAIL'}: worker restarts 0, and the RSS of the worker and the recorder flat "
          f"(the last quarter within 5 % of the one before)")
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
