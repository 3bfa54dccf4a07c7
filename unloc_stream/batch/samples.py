"""The `/unloc/samples` groups of MCAP files and their sensor frames, for training and scoring.

`read_samples` reads the small JSON groups. `iter_sample_inputs` streams the referenced sensor frames in
log-time order, decodes them (and optionally runs the model's preprocessing) in spawn worker processes with
a bounded window of work in flight, and yields each group with its inputs in sample order: memory holds only
the frames of groups that are not complete yet. `load_prepared` wraps this with an on-disk cache so that a
second run (or a resumed training) never decodes MCAP again.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import sys
import tempfile
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from unloc_core.sensors import Modality, SensorSet
from unloc_stream import topics
from unloc_stream.errors import ConfigError, FormatError, InputError, UnlocError, os_reason
from unloc_stream.progress import Progress
from unloc_stream.rig import default_sensors

CACHE_VERSION = 2


@dataclass(frozen=True)
class FrameRef:
    """One sensor frame of a group: the topic and log time of its MCAP message."""

    topic: str
    timestamp_ns: int


@dataclass(frozen=True)
class SampleGroup:
    """A common-ground-truth group: the shared pose (T_world_vehicle) and one frame per sensor."""

    index: int
    timestamp_ns: int
    position: np.ndarray  # (3,)
    orientation: np.ndarray  # (4,) x, y, z, w
    frames: dict[str, FrameRef]
    frame_id: str = topics.WORLD_FRAME
    anchor: str = ""
    source: str = ""
    raw: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)


def _open_reader(path: Path) -> Any:
    from unloc_stream.mcap.reader import McapReader

    if not Path(path).is_file():
        raise InputError(f"{path}: no such file")
    return McapReader(path)


def _sample_from_json(path: Path, obj: dict[str, Any], log_time_ns: int) -> SampleGroup:
    try:
        pos = obj["pose"]["position"]
        ori = obj["pose"]["orientation"]
        frames = {
            sensor: FrameRef(str(ref["topic"]), int(ref["timestamp_ns"]))
            for sensor, ref in obj["frames"].items()
        }
        group = SampleGroup(
            index=int(obj["index"]),
            timestamp_ns=int(obj["timestamp_ns"]),
            position=np.array([pos["x"], pos["y"], pos["z"]], dtype=np.float64),
            orientation=np.array([ori["x"], ori["y"], ori["z"], ori["w"]], dtype=np.float64),
            frames=frames,
            frame_id=str(obj.get("frame_id", topics.WORLD_FRAME)),
            anchor=str(obj.get("anchor", "")),
            source=str(obj.get("source", "")),
            raw=obj,
        )
    except (KeyError, TypeError, ValueError, OverflowError) as exc:
        raise FormatError(
            f"{path}: {topics.SAMPLES} message at log time {log_time_ns}: malformed unloc.Sample ({exc!r})"
        ) from exc
    if not (np.isfinite(group.position).all() and np.isfinite(group.orientation).all()
            and np.linalg.norm(group.orientation) > 0):
        raise FormatError(f"{path}: {topics.SAMPLES} message at log time {log_time_ns} (sample "
                         f"{group.index}): the pose is not 3 finite coordinates and a finite, non-zero "
                         f"quaternion")
    return group


def read_samples(path: Path) -> list[SampleGroup]:
    """All groups of one file sorted by index; UnlocError when the file has no `/unloc/samples`."""
    from unloc_stream.mcap.reader import decode

    path = Path(path)
    with _open_reader(path) as reader:
        names = {c.topic for c in reader.channels()}
        if topics.SAMPLES not in names and not reader.finished:
            raise FormatError(f"{path}: no {topics.SAMPLES} topic in what can be read: the file is damaged "
                             f"({reader.summary_note}); `unloc info {path}` shows where")
        if topics.SAMPLES not in names:
            raise FormatError(
                f"{path}: no {topics.SAMPLES} topic (the common-ground-truth samples); "
                "convert the dataset with `unloc convert` to add them"
            )
        out = [
            _sample_from_json(path, decode(m), m.log_time_ns)
            for m in reader.messages(topics=[topics.SAMPLES])
        ]
    if not out:
        raise FormatError(f"{path}: {topics.SAMPLES} has no messages")
    out.sort(key=lambda s: s.index)
    return out


def read_frame_samples(path: Path, sensors: Iterable[str]) -> list[SampleGroup]:
    """One group per frame of each sensor, with that frame's own pose (`/ground_truth/<sensor>`): every
    labelled frame, where `read_samples` gives the anchor-rate groups only. UnlocError naming the file
    when a sensor has no such topic."""
    from unloc_stream.mcap.reader import decode

    path = Path(path)
    sensors = list(sensors)
    wanted = {topics.ground_truth_topic(s): s for s in sensors}
    out: list[SampleGroup] = []
    with _open_reader(path) as reader:
        names = {c.topic for c in reader.channels()}
        absent = [s for t, s in wanted.items() if t not in names]
        if absent:
            missing = ", ".join(topics.ground_truth_topic(s) for s in absent)
            raise FormatError(f"{path}: no per-frame ground truth ({missing}); convert the drive again "
                             "with this unloc, or train on the samples (--frames samples)")
        for msg in reader.messages(topics=sorted(wanted)):
            sensor = wanted[msg.topic]
            try:
                d = decode(msg)
                pos = np.array([float(v) for v in d.position], dtype=np.float64)
                ori = np.array([float(v) for v in d.orientation], dtype=np.float64)
            except (TypeError, ValueError, AttributeError) as exc:
                raise FormatError(f"{path}: {msg.topic} message at log time {msg.log_time_ns}: malformed "
                                 f"pose ({exc!r})") from None
            finite = np.isfinite(pos).all() and np.isfinite(ori).all()
            if pos.shape != (3,) or ori.shape != (4,) or not finite:
                raise FormatError(f"{path}: {msg.topic} message at log time {msg.log_time_ns}: the pose is "
                                 "not 3 finite coordinates and a finite quaternion")
            t = int(msg.log_time_ns)
            out.append(SampleGroup(len(out), t, pos, ori, {sensor: FrameRef(topics.sensor_topic(sensor), t)},
                                   anchor=sensor, source="ground_truth"))
    if not out:
        raise FormatError(f"{path}: no labelled frames of {', '.join(sensors)}")
    return out


def available_sensors(samples: Iterable[SampleGroup]) -> list[str]:
    """Sensors that appear in at least one group: the default rig's in its order, then the others by name."""
    seen: set[str] = set()
    for s in samples:
        seen.update(s.frames)
    known = default_sensors().names
    return [s for s in known if s in seen] + sorted(seen - set(known))


def check_sensors(path: Path, samples: list[SampleGroup], wanted: Iterable[str]) -> None:
    """UnlocError naming the file when a wanted sensor has no frames in any group."""
    have = available_sensors(samples)
    missing = [s for s in wanted if s not in have]
    if missing:
        short = default_sensors().labels()
        names = ", ".join(f"{s} ({short[s]})" if short.get(s, s) != s else s for s in missing)
        raise ConfigError(
            f"{path}: the samples have no frames of {names}; the file has {', '.join(have) or 'none'} "
            f"(--sensors chooses the sensors to use; by default every sensor any of the files has)"
        )


def sensor_modalities(sensors: Iterable[str], rig: SensorSet | None, path: Path) -> dict[str, Modality]:
    """Each sensor's modality: the rig's; without one the default rig's, and for names it lacks the rig
    the file records (unloc/convert.json). ConfigError naming the file for a sensor of neither."""
    from unloc_stream.rig import rig_of_file

    default = default_sensors()
    out = {}
    for sensor in sensors:
        found = rig if rig is not None else default
        if sensor not in found and rig is None:
            rig = found = rig_of_file(path).sensor_set()
        if sensor not in found:
            raise ConfigError(f"{path}: sensor {sensor!r} is not in its rig ({', '.join(found)})")
        out[sensor] = found.modality_of(sensor)
    return out


# --- decoding, in worker processes ---------------------------------------------------------------

_PREPARE: Callable[[str, Any], Any] | None = None


def _set_prepare(prepare_factory: Callable[[], Callable[[str, Any], Any]] | None) -> None:
    """Build the preprocessing callable of this process once."""
    global _PREPARE
    _PREPARE = prepare_factory() if prepare_factory is not None else None


class PrepareFactory:
    """Picklable factory of the preprocessing run in decoder processes: frames → numpy-array inputs."""

    def __init__(self, cfg_dict: dict[str, Any]) -> None:
        self.cfg_dict = cfg_dict

    def __call__(self) -> Callable[[str, Any], Any]:
        """The preprocessor's `prepare_arrays` for this configuration (built in the calling process)."""
        from unloc_core.config import ModelConfig
        from unloc_core.preprocess import Preprocessor

        return Preprocessor(ModelConfig.from_dict(self.cfg_dict)).prepare_arrays


def _worker_init(prepare_factory: Callable[[], Callable[[str, Any], Any]] | None) -> None:
    """Spawned worker: one OpenCV thread (the main process owns the other cores); no torch to import."""
    import cv2

    cv2.setNumThreads(1)
    _set_prepare(prepare_factory)


def _decode_job(sensor: str, raw: Any, where: str, modality: Any = None) -> Any:
    from unloc_stream.mcap.reader import decode
    from unloc_stream.sensor_frames import to_frame

    try:
        frame = to_frame(sensor, decode(raw), modality)
        return _PREPARE(sensor, frame) if _PREPARE is not None else frame
    except UnlocError as exc:
        raise FormatError(f"{where}: {exc}") from None
    except ValueError as exc:
        raise FormatError(f"{where}: {exc}") from None


def _decode_jobs_pickled(jobs: list[tuple[str, Any, str, Any]]) -> bytes:
    # Several frames per job (fewer round trips through the pool), returned as plain pickle bytes
    # of numpy arrays: cheap to load, and no torch in the worker at all.
    return pickle.dumps([_decode_job(*job) for job in jobs], protocol=pickle.HIGHEST_PROTOCOL)


def _received(out: Any) -> Any:
    """A decoder's result as the caller uses it: prepared inputs get their arrays as tensors."""
    from unloc_core.preprocess import SensorInput, as_tensors

    return as_tensors(out) if isinstance(out, SensorInput) else out


def _as_is(out: Any) -> Any:
    return out


def _missing(path: Path, topic: str, time_ns: int) -> str:
    return f"{path}: a sample references {topic} at log time {time_ns} but the file has no message there"


def default_workers() -> int:
    """Decoder processes: all cores but one for inference (at least one)."""
    return max(1, (os.cpu_count() or 2) - 1)


def _ready() -> int:
    return os.getpid()


class DecoderPool(ProcessPoolExecutor):
    """Spawn decoder processes, started at once so that their start-up overlaps the caller's work."""

    def __init__(self, workers: int, prepare_factory: Callable[[], Callable[[str, Any], Any]] | None) -> None:
        import multiprocessing

        super().__init__(
            max_workers=workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_worker_init,
            initargs=(prepare_factory,),
        )
        self._warm = [self.submit(_ready) for _ in range(workers)]

    def started(self) -> bool:
        """True once every worker has finished its start-up."""
        return all(f.done() for f in self._warm)


def iter_sample_inputs(
    path: Path,
    samples: list[SampleGroup],
    sensors: Iterable[str],
    prepare_factory: Callable[[], Callable[[str, Any], Any]] | None = None,
    workers: int = 0,
    window: int | None = None,
    progress: Progress | None = None,
    executor: ProcessPoolExecutor | None = None,
    tensors: bool = True,
    rig: SensorSet | None = None,
) -> Iterator[tuple[SampleGroup, dict[str, Any]]]:
    """Yield (group, {sensor: frame or prepared input}) in sample order, streaming the file once.

    Only the given sensors are read; a group that lacks a sensor just has no entry for it. With
    workers > 0 decoding runs in that many spawn processes (or in `executor`, a `DecoderPool`
    the caller owns and shuts down), at most `window` messages in flight; until the pool is up, this
    process decodes itself. Prepared inputs hold torch tensors, or numpy arrays with tensors=False.
    `rig` gives the sensors' modalities (the default rig's for names it lacks).
    """
    received = _received if tensors else _as_is
    path = Path(path)
    sensors = list(sensors)
    modality = sensor_modalities(sensors, rig, path)
    order = sorted(samples, key=lambda s: s.index)
    # (topic, time) -> sensor, and how many groups still need that frame
    needed: dict[tuple[str, int], str] = {}
    refcount: dict[tuple[str, int], int] = {}
    per_topic: dict[str, list[int]] = {}
    for s in order:
        for sensor in sensors:
            ref = s.frames.get(sensor)
            if ref is None:
                continue
            key = (ref.topic, ref.timestamp_ns)
            if key not in needed:
                needed[key] = sensor
                per_topic.setdefault(ref.topic, []).append(ref.timestamp_ns)
            refcount[key] = refcount.get(key, 0) + 1
    for times in per_topic.values():
        times.sort()
    cursor = dict.fromkeys(per_topic, 0)
    seen: set[tuple[str, int]] = set()

    ready: dict[tuple[str, int], Any] = {}
    next_sample = 0

    def emit() -> Iterator[tuple[SampleGroup, dict[str, Any]]]:
        nonlocal next_sample
        while next_sample < len(order):
            s = order[next_sample]
            keys = {
                sensor: (s.frames[sensor].topic, s.frames[sensor].timestamp_ns)
                for sensor in sensors
                if sensor in s.frames
            }
            if not all(k in ready for k in keys.values()):
                return
            inputs = {sensor: ready[k] for sensor, k in keys.items()}
            for k in keys.values():
                refcount[k] -= 1
                if refcount[k] == 0:
                    del ready[k]
            next_sample += 1
            yield s, inputs

    own_pool = executor is None and workers > 0
    if own_pool:
        executor = DecoderPool(workers, prepare_factory)

    def pool_up() -> bool:
        return executor is not None and (not isinstance(executor, DecoderPool) or executor.started())

    # Until the pool's workers are up, this process decodes (the caller would only wait meanwhile).
    inline = not pool_up()
    if inline:
        _set_prepare(prepare_factory)
    per_job = max(1, len(sensors))
    max_jobs = max(2, (window or 4 * max(workers, 1) * per_job) // per_job)
    inflight: deque[tuple[list[tuple[str, int]], Future[bytes]]] = deque()
    pending: list[tuple[tuple[str, int], tuple[str, Any, str]]] = []

    def collect(limit: int) -> None:
        """Take finished work from the head; block while more than `limit` jobs are in flight."""
        while inflight and (len(inflight) > limit or inflight[0][1].done()):
            keys, fut = inflight.popleft()
            for key, out in zip(keys, pickle.loads(fut.result()), strict=True):
                ready[key] = received(out)

    def submit() -> None:
        if pending and executor is not None:
            job = [j for _, j in pending]
            inflight.append(([k for k, _ in pending], executor.submit(_decode_jobs_pickled, job)))
            pending.clear()
            collect(max_jobs - 1)

    try:
        with _open_reader(path) as reader:
            present = {c.topic for c in reader.channels()}
            absent = sorted(set(per_topic) - present)
            if absent:
                raise FormatError(
                    f"{path}: the samples reference frames of {', '.join(absent)} "
                    "but the file has no such topic"
                )
            # An indexed file streams in log-time order, so a needed time that the topic has passed
            # is missing for sure; a summary-less file is only per-chunk sorted: check at the end.
            ordered = bool(getattr(reader, "indexed", False))
            for msg in reader.messages(topics=sorted(per_topic)):
                topic, t = msg.topic, int(msg.log_time_ns)
                times = per_topic[topic]
                i = cursor[topic]
                if ordered and i < len(times) and times[i] < t:
                    raise FormatError(_missing(path, topic, times[i]))
                if (topic, t) not in needed or (topic, t) in seen:
                    continue
                seen.add((topic, t))
                while i < len(times) and times[i] <= t:
                    i += 1
                cursor[topic] = i
                key = (topic, t)
                where = f"{path}: {topic} message at log time {t}"
                inline = inline and not pool_up()
                if inline:
                    ready[key] = received(_decode_job(needed[key], msg, where, modality[needed[key]]))
                else:
                    pending.append((key, (needed[key], msg, where, modality[needed[key]])))
                    if len(pending) >= per_job:
                        submit()
                if progress is not None:
                    progress.update(1, len(getattr(msg, "data", b"")))
                yield from emit()
            submit()
            collect(0)
            yield from emit()
    finally:
        for _, fut in inflight:
            fut.cancel()
        if own_pool and executor is not None:
            executor.shutdown(wait=True, cancel_futures=True)
    for key in needed:
        if key not in seen:
            raise FormatError(_missing(path, *key))
    if next_sample < len(order):  # pragma: no cover - every frame was found, so every group completed
        raise FormatError(f"{path}: sample {order[next_sample].index} could not be completed")


class SampleFeeder:
    """`iter_sample_inputs` run in a spawned process: reading, decoding and preprocessing all happen
    there, and this process only receives the finished samples through a pipe (whose buffer bounds
    what is in flight). It keeps the caller's process, where the network runs, free of that work.

    With workers > 1 the feeder process hands decoding on to `workers - 1` processes of its own.
    """

    def __init__(self, path: Path, samples: list[SampleGroup], sensors: Iterable[str],
                 prepare_factory: Callable[[], Callable[[str, Any], Any]] | None, workers: int = 1) -> None:
        import multiprocessing

        self.path = Path(path)
        self._groups = {s.index: s for s in samples}
        ctx = multiprocessing.get_context("spawn")
        self._conn, send = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(
            target=_feed, name="unloc-feeder",  # not a daemon: it may have decoder processes of its own
            args=(self.path, samples, list(sensors), prepare_factory, max(0, workers - 1), send))
        self._proc.start()
        send.close()

    def __iter__(self) -> Iterator[tuple[SampleGroup, dict[str, Any]]]:
        while True:
            try:
                data = self._conn.recv_bytes()
            except EOFError:
                self._proc.join(timeout=5)
                raise FormatError(f"{self.path}: the decoder process ended unexpectedly "
                                 f"(exit code {self._proc.exitcode})") from None
            msg = pickle.loads(data)
            if msg[0] == "sample":
                yield self._groups[msg[1]], {s: _received(x) for s, x in msg[2].items()}
            elif msg[0] == "error":
                raise FormatError(msg[1])
            else:
                return

    def close(self) -> None:
        """Stop the feeder process: closing the pipe makes its next send fail, and it shuts down its
        decoders and exits; one that does not within 5 s is terminated."""
        self._conn.close()
        self._proc.join(timeout=5)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout=5)


def _feed(path: Path, samples: list[SampleGroup], sensors: list[str],
          prepare_factory: Callable[[], Callable[[str, Any], Any]] | None, workers: int, conn: Any) -> None:
    """The feeder process: stream the samples' prepared inputs (numpy arrays) into `conn`."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the caller decides when this process stops
    _worker_init(prepare_factory)

    def send(*msg: Any) -> None:
        conn.send_bytes(pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL))

    try:
        try:
            for group, inputs in iter_sample_inputs(path, samples, sensors, prepare_factory,
                                                    workers=workers, tensors=False):
                send("sample", group.index, inputs)
            send("done")
        except UnlocError as exc:
            send("error", str(exc))
        except BrokenPipeError:
            raise
        except Exception as exc:
            send("error", f"{path}: decoding failed: {type(exc).__name__}: {str(exc).splitlines()[0]}")
    except BrokenPipeError:  # the receiver stopped early: nothing more to say
        pass
    finally:
        conn.close()


# --- the preprocess cache --------------------------------------------------------------------------


def default_cache_dir() -> Path:
    """`$UNLOC_CACHE`, else `$XDG_CACHE_HOME/unloc`, else `~/.cache/unloc`."""
    if os.environ.get("UNLOC_CACHE"):
        return Path(os.environ["UNLOC_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "unloc"


def cache_key(path: Path, prep_id: str, kind: str = "samples") -> str:
    """Key of one file's prepared inputs: the file (path, size, mtime), the preprocessing and the kind
    of groups (`samples` or `frames`)."""
    st = Path(path).stat()
    text = "|".join(
        [str(CACHE_VERSION), str(Path(path).resolve()), str(st.st_size), str(st.st_mtime_ns), prep_id, kind]
    )
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _cache_rows(inputs: list[dict[str, Any]]) -> list[dict[str, dict[str, Any]]]:
    """Prepared inputs as plain dicts of tensors, strings and ints: a weights-only load reads them."""
    return [{s: {"modality": str(x.modality), "timestamp_ns": int(x.timestamp_ns), "tensors": dict(x.tensors)}
             for s, x in row.items()} for row in inputs]


def _from_cache_rows(rows: Any, wanted: set[str]) -> list[dict[str, Any]]:
    """Inverse of `_cache_rows` for the wanted sensors; ValueError on anything else."""
    import torch

    from unloc_core.preprocess import SensorInput
    from unloc_core.sensors import Modality

    out = []
    for row in rows:
        items = {}
        for s, x in row.items():
            if s not in wanted:
                continue
            tensors = x["tensors"]
            if not all(isinstance(t, torch.Tensor) for t in tensors.values()):
                raise ValueError("cache entry holds something other than tensors")
            items[s] = SensorInput(s, Modality(x["modality"]), dict(tensors), int(x["timestamp_ns"]))
        out.append(items)
    return out


def load_prepared(
    path: Path,
    sensors: list[str],
    prepare_factory: Callable[[], Callable[[str, Any], Any]],
    prep_id: str,
    cache_dir: Path | None,
    workers: int = 0,
    progress: Progress | None = None,
    kind: str = "samples",
) -> tuple[list[SampleGroup], list[dict[str, Any]], bool]:
    """Every group of a file with its prepared inputs, from the cache when there; (groups, inputs, hit).

    `kind` "samples" takes the `/unloc/samples` groups, "frames" every labelled frame of each sensor
    with its own pose (`read_frame_samples`). The cache holds plain tensors (read back weights-only:
    a cache file cannot run code), written atomically; a request for its sensors or fewer is served from
    it. cache_dir None disables it.
    """
    import torch

    path = Path(path)
    if kind == "frames":
        samples = read_frame_samples(path, sensors)
    else:
        samples = read_samples(path)
        check_sensors(path, samples, sensors)
    cache_file = None
    if cache_dir is not None:
        cache_file = Path(cache_dir) / f"{path.stem}-{cache_key(path, prep_id, kind)}.pt"
        if cache_file.is_file():
            try:
                blob = torch.load(cache_file, weights_only=True)
                if (
                    blob.get("version") == CACHE_VERSION
                    and len(blob["inputs"]) == len(samples)
                    and set(sensors) <= set(blob["sensors"])
                ):
                    return samples, _from_cache_rows(blob["inputs"], set(sensors)), True
            except Exception:  # a damaged or foreign cache is rebuilt, never trusted
                cache_file.unlink(missing_ok=True)
    inputs: list[dict[str, Any]] = []
    groups: list[SampleGroup] = []
    for group, x in iter_sample_inputs(path, samples, sensors, prepare_factory, workers, progress=progress):
        groups.append(group)
        inputs.append(x)
    if cache_file is not None:
        try:
            cache_file.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=cache_file.name, suffix=".partial", dir=cache_file.parent)
            os.close(fd)
        except OSError as exc:  # the cache is optional: go on without it
            print(f"unloc: warning: {cache_dir}: cannot write the prepared-input cache ({exc.strerror}); "
                  f"going on without it", file=sys.stderr)
            return groups, inputs, False
        try:
            with open(tmp, "wb") as f:  # through a file object, a failed write keeps its OSError
                torch.save({"version": CACHE_VERSION, "sensors": list(sensors),
                            "inputs": _cache_rows(inputs)}, f)
            os.replace(tmp, cache_file)
        except BaseException as exc:
            Path(tmp).unlink(missing_ok=True)
            if not isinstance(exc, OSError | RuntimeError):
                raise
            # A full disk (torch.save raises RuntimeError, the OSError its context) costs the next run the
            # preprocessing, no more.
            print(f"unloc: warning: {cache_file.parent}: the prepared inputs of {path.name} were not cached "
                  f"({os_reason(exc)}); going on without the cache", file=sys.stderr)
    return groups, inputs, False
