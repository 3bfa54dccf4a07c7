"""Offline batch scoring: a model over every sample of an MCAP file, estimates to MCAP, tracks for the report.

With a model, every group's frames are decoded and preprocessed in worker processes while the main
process runs the network on batches; each sensor goes through the network once per sample and every
combination is fused from those per-sensor poses exactly as the Localizer fuses (`unloc_core.fusion`:
weighted by the checkpoint's held-out errors, or the equal mean). Without a model, the
`unloc.PoseEstimate` channels already in a file (say, recorded from the live pipeline) are scored
against the ground truth interpolated at each estimate's time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from unloc_core.metrics import interpolate_poses
from unloc_core.sensors import SensorSet
from unloc_stream import topics
from unloc_stream.batch.background import Prefetch
from unloc_stream.batch.estimate_sink import Combination, EstimateSink, SinkProcess
from unloc_stream.batch.report import Track
from unloc_stream.batch.samples import (
    PrepareFactory,
    SampleFeeder,
    SampleGroup,
    available_sensors,
    iter_sample_inputs,
    read_samples,
)
from unloc_stream.errors import ConfigError, FormatError, InputError, UnlocError
from unloc_stream.frames import frames_metadata_of
from unloc_stream.progress import Progress
from unloc_stream.rig import default_sensors, known_sensors, paper_sensors

TABLE_II: tuple[str, ...] = ("L1", "L2", "C1", "R", "L1+C1+R", "L2+C2+R", "L1+L2+R", "all")
"""The sensor combinations of the paper's ablation (Table II)."""

ESTIMATE_PREFIX = "/unloc/estimate/"


def sensor_order(sensors: Iterable[str], rig: SensorSet | None = None) -> tuple[str, ...]:
    """Sensors in the canonical order (L1 L2 C1 C2 C3 R, the rest of the default rig, then `rig`'s order,
    then by name)."""
    order: dict[str, int] = {}
    for s in [*paper_sensors(), *default_sensors(), *(rig or ())]:
        order.setdefault(s, len(order))
    return tuple(sorted(set(sensors), key=lambda s: (order.get(s, len(order)), s)))


def combination_name(sensors: Iterable[str]) -> str:
    """'L1+C1+R': the sensors' short names (their names where they have none) joined by '+' in canonical
    order."""
    return "+".join(default_sensors().short_name(s) for s in sensor_order(sensors))


def ablation_combinations(available: Sequence[str], names: Sequence[str] = TABLE_II,
                          known: SensorSet | None = None) -> tuple[list[Combination], list[str]]:
    """The combinations of `names` (default Table II; `all` is every available sensor) that the
    available sensors allow, and the names of those skipped."""
    have = set(available)
    out: list[Combination] = []
    skipped: list[str] = []
    for name in names:
        sensors = sensor_order(have) if name == "all" else (known or default_sensors()).resolve_many(
            name.split("+"))
        if set(sensors) <= have and sensors:
            out.append(Combination(name, sensor_order(sensors)))
        else:
            skipped.append(name)
    return out, skipped


def selected_combinations(sensors: Sequence[str]) -> list[Combination]:
    """`fused` over the selected sensors, then each sensor alone under its short name."""
    ordered = sensor_order(sensors)
    out = [Combination("fused", ordered)]
    out += [Combination(default_sensors().short_name(s), (s,)) for s in ordered]
    return out


@dataclass
class ScoreResult:
    """What a scoring run produced: one track per combination and its timing."""

    tracks: dict[str, Track]
    samples: int
    seconds: float
    inference_seconds: float
    combinations: list[Combination]
    skipped: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    first_batch: tuple[int, float] = (0, 0.0)  # samples and seconds when the first batch was written
    fusion: str = ""  # how the combinations were fused (Fusion.describe)
    world_frame: str = ""  # the file's metadata dataset.world_frame ("" when it has none)
    map_origin: tuple[float, float] = (0.0, 0.0)  # its frames metadata map_origin_x, _y (the report's labels)
    refine: str = ""  # "none" (the paper's regression) or "retrieval" (the place map)

    @property
    def samples_per_s(self) -> float:
        """Samples scored per second of wall time (decoding, inference and writing together)."""
        return self.samples / self.seconds if self.seconds > 0 else 0.0

    @property
    def steady_samples_per_s(self) -> float:
        """Samples per second after the first batch: without opening the file and starting the workers."""
        n0, t0 = self.first_batch
        if self.samples <= n0 or self.seconds <= t0:
            return self.samples_per_s
        return (self.samples - n0) / (self.seconds - t0)


def world_frame_of(path: Path) -> str:
    """The `world` frame a converted file's poses are in (metadata `dataset`, key `world_frame`: Oxford's
    "UTM: x northing, y easting, z down"); "" when the file does not say."""
    from unloc_stream.mcap.reader import McapReader

    with McapReader(path) as reader:
        for record in reader.metadata():
            if record.name == "dataset" and record.data.get("world_frame"):
                return record.data["world_frame"]
    return ""


def map_origin_of(path: Path) -> tuple[float, float]:
    """The map origin's x and y (m) of a file in REP-103 frames (metadata `frames`, keys `map_origin_x`,
    `map_origin_y`: the UTM grid corner the map starts at); (0, 0) in files converted before."""
    meta = frames_metadata_of(path) or {}
    try:
        origin = (float(meta.get("map_origin_x", 0.0)), float(meta.get("map_origin_y", 0.0)))
    except ValueError:
        raise FormatError(f"{path}: metadata frames: map_origin_x/_y is not a number") from None
    if not all(math.isfinite(v) for v in origin):
        raise FormatError(f"{path}: metadata frames: map_origin_x/_y is not finite")
    return origin


def plan_sensors(
    path: Path,
    samples: list[SampleGroup],
    model_set: SensorSet,
    requested: Sequence[str] | None,
    ablation: bool,
    model_path: Path,
    combinations: Sequence[str] | None = None,
) -> tuple[list[Combination], list[str], tuple[str, ...]]:
    """Combinations to score, skipped Table II names and the sensors to decode; UnlocError on a mismatch.
    `combinations` names them explicitly (`L1`, `L1+C1+R`, `all`), as --ablation does Table II's."""
    model_sensors, known = model_set.names, known_sensors(model_set)
    in_file = available_sensors(samples)
    usable = [s for s in in_file if s in model_sensors]
    if not usable:
        raise UnlocError(
            f"{model_path}: the model was trained for {', '.join(model_sensors)} but {path} has frames of "
            f"{', '.join(in_file)} only"
        )
    if requested is not None:
        lacking = [s for s in requested if s not in model_sensors]
        if lacking:
            raise UnlocError(
                f"{model_path}: the model lacks sensor(s) {', '.join(lacking)} "
                f"(it has {', '.join(model_sensors)})"
            )
        absent = [s for s in requested if s not in in_file]
        if absent:
            raise UnlocError(
                f"{path}: no frames of {', '.join(absent)} in the samples (the file has {', '.join(in_file)})"
            )
    if combinations:
        for name in combinations:
            if name != "all":
                try:
                    known.resolve_many(name.split("+"))
                except ValueError as exc:
                    raise ConfigError(f"--combinations {name}: {exc}") from None
        combos, skipped = ablation_combinations(usable, combinations, known)
        if skipped:
            raise ConfigError(f"{path}: --combinations {', '.join(skipped)} need sensors that the model and "
                             f"the file do not both have (they have {', '.join(usable)})")
    elif ablation:
        combos, skipped = ablation_combinations(requested if requested is not None else usable)
        if not combos:
            raise UnlocError(
                f"{path}: none of the Table II combinations fits the sensors {', '.join(usable)}"
            )
    else:
        combos, skipped = selected_combinations(requested if requested is not None else usable), []
    needed = sensor_order({s for c in combos for s in c.sensors})
    return combos, skipped, needed


def score_with_model(
    path: Path,
    model_path: Path,
    out_path: Path | None,
    sensors: str | Sequence[str] | None = None,
    ablation: bool = False,
    batch_size: int = 8,
    workers: int = 1,
    device: str = "auto",
    progress: bool = True,
    threads: int | None = None,
    fusion: str = "auto",
    refine: str = "auto",
    combinations: Sequence[str] | None = None,
) -> ScoreResult:
    """Run the checkpoint over every sample of `path`; write the estimates to `out_path` when given.
    `fusion` (auto, mean, weighted) is how each combination's poses become one (unloc_core.fusion);
    `refine` (auto, none, retrieval, retrieval-turned) whether each sensor's pose is regressed or
    retrieved from the checkpoint's place map (unloc_core.place_map)."""
    from unloc_stream.mcap.writer import check_writable_dir

    if out_path is not None:  # said at once, not after the first batch in the sink process
        check_writable_dir(Path(out_path))
    from unloc_core.fusion import choose_fusion
    from unloc_core.localizer import Localizer, refine_mode
    from unloc_stream.rig import load_checkpoint

    path, model_path = Path(path), Path(model_path)
    samples = read_samples(path)
    try:
        ckpt = load_checkpoint(model_path)
    except ValueError as exc:
        raise UnlocError(str(exc)) from None
    try:
        mode = refine_mode(refine, ckpt.place_map, str(model_path))
        fuser = choose_fusion(fusion, ckpt.meta, ckpt.sensors, str(model_path), refined=mode != "none")
    except ValueError as exc:
        raise UnlocError(str(exc)) from None
    check_model_frame(model_path, ckpt.meta, path)
    try:
        requested = list(known_sensors(ckpt.sensor_set).resolve_many(sensors)) if sensors else None
    except ValueError as exc:
        raise ConfigError(f"--sensors: {exc}") from None
    plan = plan_sensors(path, samples, ckpt.sensor_set, requested, ablation, model_path, combinations)
    # The feeder process (spawn; numpy and OpenCV, no torch) starts reading and decoding while this
    # process builds the network.
    combos, needed = plan[0], plan[2]
    feeder = (SampleFeeder(path, samples, needed, PrepareFactory(ckpt.config.to_dict()), workers)
              if workers > 0 else None)
    # With worker processes the fusing and writing run in one more too (no GIL shared with the network).
    metadata = {"source": str(path), "model": str(model_path), "model_id": ckpt.model_id,
                "combinations": ",".join(c.name for c in combos),
                "fusion": fuser.describe(needed, ckpt.sensor_set.labels()),
                "refine": mode}
    sink_kind = SinkProcess if feeder is not None else EstimateSink
    try:
        sink = sink_kind(out_path, combos, samples, metadata, ckpt.model_id, fuser,
                         frames_metadata_of(path))
        try:
            try:
                model = ckpt.build_model()
                # Only the per-sensor poses are used here; the sink fuses every combination.
                localizer = Localizer(model, ckpt.normalizer, ckpt.sensor_set, ckpt.model_id, device,
                                      place_map=ckpt.place_map, refine=mode)
            except ValueError as exc:
                raise UnlocError(str(exc)) from None
            result = _score(path, samples, localizer, feeder, sink, plan, batch_size, workers, progress,
                            threads)
            result.fusion = metadata["fusion"]
            result.world_frame = world_frame_of(path)
            result.map_origin = map_origin_of(path)
            result.refine = mode
            return result
        except BaseException:
            sink.abort()
            raise
    finally:
        if feeder is not None:
            feeder.close()


def _score(
    path: Path,
    samples: list[SampleGroup],
    localizer: Any,
    feeder: SampleFeeder | None,
    sink: EstimateSink | SinkProcess,
    plan: tuple[list[Combination], list[str], tuple[str, ...]],
    batch_size: int,
    workers: int,
    progress: bool,
    threads: int | None,
) -> ScoreResult:
    """The scoring loop of `score_with_model` over an open Localizer, sample feeder (None: decode here)
    and estimate sink; the caller aborts the sink when this raises."""
    import torch

    combos, skipped, needed = plan
    if threads:
        torch.set_num_threads(threads)
    elif localizer.device.type == "cpu":
        import os

        torch.set_num_threads(max(1, (os.cpu_count() or 1) - workers))
    notes: list[str] = []
    if skipped:
        notes.append(f"Table II combinations without the sensors they need, not scored: {', '.join(skipped)}")
    factory = PrepareFactory(localizer.cfg.to_dict())
    start = time.perf_counter()
    infer_s = 0.0
    count = 0
    first: list[float] = [0, 0.0]
    bar = Progress(f"score {path.name}", total=len(samples), unit="samples", enabled=progress)
    batch: list[tuple[SampleGroup, dict[str, Any]]] = []
    # Samples arrive ahead in one thread (from the feeder process, or decoded here without one).
    source = feeder if feeder is not None else iter_sample_inputs(path, samples, needed, factory)
    stream = Prefetch(source, depth=2 * batch_size, name="score-read")

    def flush() -> None:
        nonlocal infer_s, count, batch
        if not batch:
            return
        t0 = time.perf_counter()
        preds = localizer.predict_prepared([x for _, x in batch])
        dt = time.perf_counter() - t0
        infer_s += dt
        count += len(batch)
        if first[0] == 0:
            first[:] = [count, time.perf_counter() - start]
        latency_ms = dt * 1000.0 / len(batch)
        rows = []
        for (group, inputs), pred in zip(batch, preds, strict=True):
            poses = {s: (p.position, p.orientation_xyzw, int(inputs[s].timestamp_ns))
                     for s, p in pred.per_sensor.items()}
            rows.append((group.index, poses, latency_ms))
        sink.add_batch(rows)
        bar.update(len(batch), extra=f"inference {count / max(infer_s, 1e-9):.1f} samples/s")
        batch = []

    empty = 0
    try:
        for group, inputs in stream:
            if not inputs:
                empty += 1
                continue
            batch.append((group, inputs))
            if len(batch) >= batch_size:
                flush()
        flush()
    finally:
        stream.close()
    bar.close()
    if empty:
        notes.append(f"{empty} samples have none of the sensors {', '.join(needed)}; not scored")
    tracks = sink.close()
    seconds = time.perf_counter() - start
    return ScoreResult(
        tracks,
        count,
        seconds,
        infer_s,
        combos,
        skipped,
        notes,
        (int(first[0]), float(first[1])),
    )


# --- scoring estimates already in a file ---------------------------------------------------------


def _truth_from(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, str, set[str]] | None:
    """Dense truth of a file: every `/ground_truth/<sensor>` pose and every sample pose, merged by time
    (with the topics read and the frames their poses are in)."""
    from unloc_stream.mcap.reader import McapReader, decode

    with McapReader(path) as reader:
        names = {c.topic: c for c in reader.channels()}
        gt_topics = sorted(t for t in names if t.startswith("/ground_truth/"))
        wanted = [*gt_topics, *([topics.SAMPLES] if topics.SAMPLES in names else [])]
        if not wanted:
            return None
        stamps: list[int] = []
        pos: list[list[float]] = []
        quat: list[list[float]] = []
        frame_ids: set[str] = set()
        for msg in reader.messages(topics=wanted):
            d = decode(msg)
            frame_ids.add(str(d.get("frame_id", "")) if msg.topic == topics.SAMPLES else d.frame_id)
            if msg.topic == topics.SAMPLES:
                p, o = d["pose"]["position"], d["pose"]["orientation"]
                stamps.append(int(d["timestamp_ns"]))
                pos.append([p["x"], p["y"], p["z"]])
                quat.append([o["x"], o["y"], o["z"], o["w"]])
            else:
                stamps.append(int(d.timestamp_ns))
                pos.append(list(map(float, d.position)))
                quat.append(list(map(float, d.orientation)))
    if not stamps:
        return None
    t = np.asarray(stamps, dtype=np.int64)
    order = np.argsort(t, kind="stable")
    t = t[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    p_arr = np.asarray(pos, dtype=np.float64)[order][keep]
    q_arr = np.asarray(quat, dtype=np.float64)[order][keep]
    return t[keep], p_arr, q_arr, ", ".join(wanted), frame_ids


def check_model_frame(model_path: Path, meta: dict, path: Path) -> None:
    """UnlocError when the checkpoint was trained on poses in another frame than the file's (a checkpoint
    that does not record its frame is taken as it is)."""
    from unloc_stream.frames import frame_text, frames_metadata_of, pose_frame

    trained = meta.get("frame") if isinstance(meta, dict) else None
    if not trained:
        return
    here = pose_frame(frames_metadata_of(path))
    if trained != here:
        raise UnlocError(f"{model_path}: trained on poses in {frame_text(trained)} but {path} has them in "
                         f"{frame_text(here)}: its estimates would not be comparable; train on drives "
                         "converted alike")


def check_same_frame(poses_path: Path, estimate_frames: set[str], truth_path: Path, truth_frames: set[str]
                     ) -> None:
    """UnlocError when the estimates and the truth are in different frames (a file converted before the
    REP-103 frames holds `world` poses, one converted since `map` poses): their errors would mean nothing."""
    est, truth = estimate_frames - {""}, truth_frames - {""}
    if est and truth and est != truth:
        raise UnlocError(
            f"{poses_path}: the estimates are in frame {', '.join(sorted(est))} but the truth of "
            f"{truth_path} in {', '.join(sorted(truth))}: score them against the file they were made from, "
            "or convert the drive again and score again")


def score_recorded(poses_path: Path, truth_path: Path | None = None) -> ScoreResult:
    """Score the `unloc.PoseEstimate` channels of a file against the truth at each estimate's time."""
    from unloc_stream.mcap.reader import McapReader, decode

    poses_path = Path(poses_path)
    if not poses_path.is_file():
        raise InputError(f"{poses_path}: no such file")
    start = time.perf_counter()
    with McapReader(poses_path) as reader:
        est_topics = sorted(
            c.topic
            for c in reader.channels()
            if c.topic.startswith(ESTIMATE_PREFIX) and c.schema_name == "unloc.PoseEstimate"
        )
        if not est_topics:
            raise FormatError(
                f"{poses_path}: no {ESTIMATE_PREFIX}<combination> topic (unloc.PoseEstimate) to score; "
                "give --model to run a model over the samples instead"
            )
        rows: dict[str, list[tuple[int, int, list[float]]]] = {}
        estimate_frames: set[str] = set()
        for msg in reader.messages(topics=est_topics):
            d = decode(msg)
            estimate_frames.add(str(d.get("frame_id", "")) if isinstance(d, dict) else "")
            name = msg.topic[len(ESTIMATE_PREFIX) :]
            try:
                p, o = d["pose"]["position"], d["pose"]["orientation"]
                values = [float(v) for v in (p["x"], p["y"], p["z"], o["x"], o["y"], o["z"], o["w"])]
                if not all(math.isfinite(v) for v in values):
                    raise ValueError("a coordinate or quaternion element is not finite")
                rows.setdefault(name, []).append(
                    (int(d["timestamp_ns"]), int(d.get("sample_index", -1)), values)
                )
            except (KeyError, TypeError, ValueError, OverflowError) as exc:
                raise UnlocError(
                    f"{poses_path}: {msg.topic} at log time {msg.log_time_ns}: "
                    f"malformed unloc.PoseEstimate ({exc!r})"
                ) from None
    truth_src = Path(truth_path) if truth_path is not None else poses_path
    if truth_path is not None and not truth_src.is_file():
        raise InputError(f"{truth_src}: no such file")
    truth = _truth_from(truth_src)
    if truth is None:
        raise FormatError(
            f"{truth_src}: no ground truth: neither {topics.SAMPLES} nor /ground_truth/<sensor> topics; "
            "give --truth SOURCE.mcap (the converted file the poses were made from)"
        )
    t_times, t_pos, t_quat, truth_topics, truth_frames = truth
    check_same_frame(poses_path, estimate_frames, truth_src, truth_frames)
    tracks: dict[str, Track] = {}
    notes = [f"truth: {truth_src} ({truth_topics}), interpolated at each estimate's time"]
    count = 0
    for name, items in rows.items():
        items.sort(key=lambda r: r[0])
        stamps = np.asarray([r[0] for r in items], dtype=np.int64)
        vals = np.asarray([r[2] for r in items], dtype=np.float64)
        tp, tq, inside = interpolate_poses(t_times, t_pos, t_quat, stamps)
        if not inside.all():
            notes.append(
                f"{name}: {int((~inside).sum())} of {len(stamps)} estimates outside the truth's time "
                "range, not scored"
            )
        if not inside.any():
            continue
        idx = np.asarray([r[1] for r in items], dtype=np.int64)
        tracks[name] = Track(
            name, stamps[inside], tp[inside], tq[inside], vals[inside, :3], vals[inside, 3:], idx[inside]
        )
        count = max(count, int(inside.sum()))
    if not tracks:
        raise UnlocError(
            f"{poses_path}: no estimate lies within the truth's time range "
            f"[{int(t_times[0])}, {int(t_times[-1])}] ns of {truth_src}"
        )
    combos = [Combination(n, ()) for n in tracks]
    src = truth_src if world_frame_of(truth_src) or truth_src == poses_path else poses_path
    return ScoreResult(tracks, count, time.perf_counter() - start, 0.0, combos, [], notes,
                       world_frame=world_frame_of(src), map_origin=map_origin_of(src))
