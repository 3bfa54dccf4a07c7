"""The pipeline's process management: start recorder, worker and replay, stop them, sum up their figures."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from unloc_stream.errors import NetworkError
from unloc_stream.live.record_settings import RecordSettings
from unloc_stream.live.replay import ReplaySettings
from unloc_stream.live.worker_settings import WorkerSettings

STOP_TIMEOUT_S = 30.0


@dataclass
class PipelineSpec:
    """What `unloc pipeline` was asked to do."""

    replay: ReplaySettings
    """The replay's settings, handed to its process as they are (its file is the pipeline's input)."""
    worker: WorkerSettings
    """The worker's settings, handed to its process as they are."""
    output: Path
    drain_s: float = 2.0
    startup_timeout_s: float = 120.0
    prefix: str = "unloc/car"
    record: RecordSettings | None = None
    """The recording's settings (compression, idle priority), handed to its process as they are; its file
    is `output`."""
    shm: bool = True
    """The three processes send through Zenoh's shared memory (`--no-shm`: through the socket)."""
    quiet: bool = False
    """No status lines, no progress line of the replay, no ready line of the worker (`--quiet`)."""


def _say(spec: PipelineSpec, text: str) -> None:
    """A status line on stderr, unless --quiet."""
    if not spec.quiet:
        print(text, file=sys.stderr, flush=True)


def _unloc(*args: str) -> list[str]:
    return [sys.executable, "-m", "unloc_stream", *args]


def _stop(proc: subprocess.Popen, sig: int = signal.SIGINT, timeout_s: float = STOP_TIMEOUT_S) -> int:
    """Ask a child to finish (SIGINT), kill it if it does not within the timeout; its exit code."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
    return int(proc.returncode)


def _interrupt_on(*signals: int) -> dict[int, Any]:
    """SIGHUP (the terminal closed) and SIGTERM stop the pipeline as Ctrl-C does: its children are
    stopped and no output is left (by default either signal would end it at once, children left
    running); the previous handlers, to put back."""

    from unloc_stream.live.signals import catchable

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    return {sig: signal.signal(sig, interrupt) for sig in catchable(*signals)}


def _wait_tokens(session: Any, keys: list[str], procs: dict[str, subprocess.Popen], timeout_s: float) -> None:
    """Block until every liveliness key is held; UnlocError when a child dies or the time is up."""
    deadline = time.monotonic() + timeout_s
    missing = list(keys)
    while missing:
        for name, proc in procs.items():
            if proc.poll() is not None:
                raise NetworkError(f"pipeline: {name} exited with code {proc.returncode} while starting")
        for key in list(missing):
            if any(r.ok is not None for r in session.liveliness().get(key, timeout=0.5)):
                missing.remove(key)
        if missing and time.monotonic() > deadline:
            raise NetworkError(f"pipeline: {', '.join(missing)} did not come up within {timeout_s:g} s")
        if missing:
            time.sleep(0.1)


def run_pipeline(spec: PipelineSpec) -> dict[str, Any]:
    """Run the three processes to the end of the replay; the summary of all three."""
    from unloc_stream.live.config import ZenohOptions, free_port, session_scope
    from unloc_stream.live.recorder import recorder_token_key
    from unloc_stream.live.signals import child_environment
    from unloc_stream.live.worker import worker_token_key
    from unloc_stream.mcap.writer import partial_path

    port = free_port()
    hub = f"tcp/127.0.0.1:{port}"
    net = ["--prefix", spec.prefix, "--mode", "peer", *([] if spec.shm else ["--no-shm"])]
    joined = [*net, "--connect", hub, "--listen", "tcp/127.0.0.1:0"]
    procs: dict[str, subprocess.Popen] = {}
    with tempfile.TemporaryDirectory(prefix="unloc-pipeline-") as tmp:
        sums = {n: Path(tmp) / f"{n}.json" for n in ("replay", "worker", "recorder")}
        # --force: the pipeline has checked the output already (and --force of its own replaces it).
        record_settings = Path(tmp) / "record-settings.json"
        record = replace(spec.record or RecordSettings(spec.output), out=spec.output, force=True,
                         name="pipeline")
        record_settings.write_text(record.to_json())
        rec_cmd = _unloc("record", "--settings", str(record_settings), "--quiet",
                         "--summary-json", str(sums["recorder"]), *net,
                         "--listen", hub)
        worker_settings = Path(tmp) / "worker-settings.json"
        worker_settings.write_text(spec.worker.to_json())
        work_cmd = _unloc("localize", "--settings", str(worker_settings), "--summary-json",
                          str(sums["worker"]), *joined, *(["--quiet"] if spec.quiet else []))
        tokens = [recorder_token_key(spec.prefix, "pipeline"),
                  worker_token_key(spec.prefix, spec.worker.name)]
        # The replay's progress line (frames/s, ETA) is the pipeline's, unless --quiet.
        replay_settings = Path(tmp) / "replay-settings.json"
        replay_settings.write_text(replace(spec.replay, wait_subscribers=10.0, wait_for=tuple(tokens)
                                           ).to_json())
        rep_cmd = _unloc("replay", "--settings", str(replay_settings), "--summary-json", str(sums["replay"]),
                         *joined, *(["--quiet"] if spec.quiet else []))
        codes: dict[str, int] = {}
        started = time.monotonic()
        finished = False
        hangups = _interrupt_on(signal.SIGHUP, signal.SIGTERM)
        try:
            _say(spec, f"pipeline: starting the recorder ({spec.output}) and the worker "
                       f"(loading {spec.worker.model})")
            # Each child ends with this process, however it dies (SIGKILL too): see die_with_parent.
            env = child_environment()
            procs["recorder"] = subprocess.Popen(rec_cmd, stdout=subprocess.DEVNULL, env=env)
            procs["worker"] = subprocess.Popen(work_cmd, stdout=subprocess.DEVNULL, env=env)
            opts = ZenohOptions("peer", [hub], ["tcp/127.0.0.1:0"], None, spec.prefix, spec.shm)
            with session_scope(opts) as session:
                _wait_tokens(session, tokens, procs, spec.startup_timeout_s)
            _say(spec, f"pipeline: both up after {time.monotonic() - started:.1f} s; replaying "
                       f"{spec.replay.file}")
            procs["replay"] = subprocess.Popen(rep_cmd, stdout=subprocess.DEVNULL, env=env)
            while procs["replay"].poll() is None:
                for name in ("worker", "recorder"):
                    if procs[name].poll() is not None:
                        raise NetworkError(f"pipeline: {name} exited with code {procs[name].returncode} "
                                         f"during the replay")
                time.sleep(0.1)
            codes["replay"] = int(procs["replay"].returncode)
            time.sleep(max(0.0, spec.drain_s))
            codes["worker"] = _stop(procs["worker"])
            codes["recorder"] = _stop(procs["recorder"])
            finished = True
        finally:
            for name, proc in procs.items():
                if proc.poll() is None:
                    codes[name] = _stop(proc, signal.SIGTERM, 10.0)
                codes.setdefault(name, int(proc.returncode))
            if not finished or any(codes.values()):
                # A run that failed (a child's error is on stderr) leaves no output behind.
                for path in (spec.output, partial_path(spec.output)):
                    path.unlink(missing_ok=True)
            for sig, handler in hangups.items():
                signal.signal(sig, handler)
        wall = time.monotonic() - started
        figures = {n: json.loads(p.read_text()) if p.is_file() else None for n, p in sums.items()}
    return _summary(spec, figures, codes, wall)


def _summary(spec: PipelineSpec, figures: dict[str, Any], codes: dict[str, int], wall_s: float
             ) -> dict[str, Any]:
    replay = figures.get("replay") or {}
    worker = figures.get("worker") or {}
    recorder = figures.get("recorder") or {}
    sent = replay.get("per_topic", {})
    transport = worker.get("transport_ms") or {}
    from unloc_stream.live.replay import sensor_topics

    topic_of = {sensor: topic for topic, sensor in sensor_topics(spec.replay.file).items()}
    per_sensor = {}
    for sensor, st in (worker.get("sensors") or {}).items():
        n_sent = int(sent.get(topic_of.get(sensor, f"/{sensor}"), 0))
        tr = transport.get(sensor) or {}
        skipped, before = int(tr.get("ring_skipped", 0)), int(tr.get("before_first", 0))
        lost = max(0, n_sent - st["frames_in"] - skipped - before)
        per_sensor[sensor] = {"sent": n_sent, "received": st["frames_in"], "skipped": skipped,
                              "before_first": before, "lost": lost, "used": st["frames_used"],
                              "stale": st["dropped_stale"], "bad": st["bad_payloads"],
                              "transport_ms": transport.get(sensor)}
    return {
        "file": str(spec.replay.file), "output": str(spec.output), "wall_s": round(wall_s, 3),
        "frames_replayed": int(replay.get("messages", 0)),
        "poses": int(worker.get("estimates_published", 0)),
        "predictions_skipped": int(worker.get("predictions_skipped", 0)),
        "latency_ms": worker.get("latency_ms"),
        "sensors": per_sensor,
        "recorded": int(recorder.get("messages", 0)),
        "recorded_estimates": int(recorder.get("per_topic", {}).get(
            f"/unloc/estimate/{spec.worker.name}", 0)),
        "recorder_lost": {t: int(n) for t, n in (recorder.get("lost") or {}).items()},
        "recorder_dropped": {t: int(n) for t, n in (recorder.get("dropped_queue_full") or {}).items()},
        "recorded_short": {t: n - int(recorder.get("per_topic", {}).get(t, 0)) for t, n in sent.items()
                           if n > int(recorder.get("per_topic", {}).get(t, 0))},
        "exit_codes": codes,
        "fast": bool(spec.replay.fast),
        "preloaded_bytes": replay.get("preloaded_bytes"),
    }
