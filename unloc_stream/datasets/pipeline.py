"""The conversion engine shared by every dataset: list, decode in parallel, write one MCAP in time order.

Sensor frames, the dataset's own messages, each frame's ground-truth pose and the sample groups go
to one writer in log-time order (a group follows the last frame it names, a few milliseconds later in
the stream). Output is deterministic: chunks close by size only, metadata carries no wall-clock time,
ties are ordered by sensor and topic.
"""

from __future__ import annotations

import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from unloc_stream import topics
from unloc_stream.datasets.base import ConvertOptions, Listing, SourceFrame, warn
from unloc_stream.datasets.decoding import Skipped, decode_ordered
from unloc_stream.datasets.groundtruth import build_samples, choose_anchor, frame_poses
from unloc_stream.errors import FormatError
from unloc_stream.mcap import foxglove_msgs as fm
from unloc_stream.progress import Progress

SAMPLE_SCHEMA = "unloc.Sample"
# Chunks close on size only (a time-based flush would make the bytes depend on the machine's speed).
NO_TIME_FLUSH_S = None  # size-only chunks: byte-identical output for the same input


@dataclass
class Summary:
    """What a conversion wrote: message counts per topic, skipped frames, sizes and time taken."""

    output: Path
    counts: dict[str, int] = field(default_factory=dict)
    frames: int = 0
    samples: int = 0
    skipped: list[str] = field(default_factory=list)
    bytes_in: int = 0
    bytes_out: int = 0
    seconds: float = 0.0
    span_s: float = 0.0
    gt_source: str = "none"
    jobs: int = 0

    def lines(self) -> list[str]:
        """Human-readable end summary."""
        mb_s = self.bytes_out / 1e6 / max(self.seconds, 1e-9)
        rtf = self.span_s / max(self.seconds, 1e-9)
        where = f"{self.jobs} decoder process{'es' if self.jobs > 1 else ''}" if self.jobs else "decoded here"
        # The progress line's rate is of the input read ("read MB/s"), this one of the file written.
        out = [
            f"wrote {self.output}: {self.bytes_out / 1e6:.1f} MB, {self.frames} frames, "
            f"{self.samples} samples (ground truth: {self.gt_source}) in {self.seconds:.1f} s "
            f"({mb_s:.1f} MB/s written, {rtf:.1f}x real time; {where})"
        ]
        out += [f"  {topic}: {n}" for topic, n in sorted(self.counts.items())]
        if self.skipped:
            out.append(f"skipped {len(self.skipped)} bad input(s):")
            out += [f"  {reason}" for reason in self.skipped]
        return out


def _gt_and_samples(
    listing: Listing, max_gap_ns: int | None
) -> tuple[dict[tuple[str, int], tuple], list[dict]]:
    """Per-frame vehicle poses keyed by (sensor, time) and the sample groups."""
    traj = listing.trajectory
    if traj is None:
        return {}, []
    by_sensor: dict[str, list[SourceFrame]] = {}
    for f in listing.frames:
        by_sensor.setdefault(f.sensor, []).append(f)
    poses = {}
    frame_pose: dict[tuple[str, int], tuple] = {}
    for sensor, frames in by_sensor.items():
        times = np.array([f.timestamp_ns for f in frames], dtype=np.int64)
        fp = frame_poses(traj, times)
        poses[sensor] = fp
        k = 0
        for t, covered in zip(times, fp.covered, strict=True):
            if covered:
                frame_pose[(sensor, int(t))] = (fp.positions[k], fp.quats_xyzw[k])
                k += 1
    from unloc_stream.rig import default_sensors

    model_sensors = [s for s in default_sensors() if s in poses]
    if not model_sensors:
        return frame_pose, []
    anchor = choose_anchor(model_sensors)
    sensor_topics = {s: by_sensor[s][0].topic for s in model_sensors}
    samples = build_samples(traj, {s: poses[s] for s in model_sensors}, sensor_topics, anchor, max_gap_ns,
                            topics.WORLD_FRAME)
    return frame_pose, samples


def _close(results: object) -> None:
    """Stop the decoder workers of an unfinished result iterator."""
    close = getattr(results, "close", None)
    if close is not None:
        close()


def convert_listing(
    listing: Listing,
    output: Path,
    options: ConvertOptions,
    jobs: int = 1,
    compression: str = "zstd",
    chunk_size: int = 4 * 1024 * 1024,
    max_gap_s: float | None = 1.0,
    zstd_level: int = 3,
    progress: bool = True,
    stream: TextIO | None = None,
    window: int = 64,
    chunk: int = 8,
) -> Summary:
    """Write the listing's frames, messages and ground truth to `output`; no file is left on failure."""
    from unloc_stream.mcap.writer import McapWriter

    t_start = time.monotonic()
    output = Path(output)
    summary = Summary(output=output, skipped=list(listing.skipped), jobs=max(0, jobs))
    max_gap_ns = None if max_gap_s is None or max_gap_s <= 0 else round(max_gap_s * 1e9)
    frames = listing.frames
    # Workers start decoding now; the ground truth is computed while they start up.
    results = decode_ordered(frames, jobs, options.skip_bad, window=window, chunk=chunk)
    try:
        frame_pose, samples = _gt_and_samples(listing, max_gap_ns)
    except ValueError as exc:
        _close(results)
        raise FormatError(f"ground truth: {exc}") from None
    except BaseException:
        _close(results)
        raise
    summary.gt_source = listing.trajectory.source if listing.trajectory is not None else "none"
    index_of = {(f.sensor, f.timestamp_ns): i for i, f in enumerate(frames)}
    # A group is released once every frame it names has been decoded (or skipped).
    # Without --skip-bad any bad frame stops the conversion, so a group can follow its anchor frame.
    pending: deque[tuple[int, dict]] = deque(
        (
            max(index_of[(s, ref["timestamp_ns"])] for s, ref in g["frames"].items())
            if options.skip_bad
            else index_of[(g["anchor"], g["timestamp_ns"])],
            g,
        )
        for g in samples
    )
    failed: set[tuple[str, int]] = set()
    warned: set[str] = set()  # the kinds of the decoders' once-per-conversion warnings given
    bad_frames: list[str] = []  # the reasons of the frames skipped while decoding, in order
    t_first = min([f.timestamp_ns for f in frames] + [m.log_time_ns for m in listing.messages[:1]])
    t_last = max([frames[-1].timestamp_ns] + [m.log_time_ns for m in listing.messages[-1:]])
    summary.span_s = (t_last - t_first) / 1e9
    schema_cache: dict[str, bytes] = {}

    def schema_bytes(name: str) -> bytes:
        if name not in schema_cache:
            schema_cache[name] = fm.schema_data(name)
        return schema_cache[name]

    sequence: dict[str, int] = {}

    def seq(topic: str) -> int:
        sequence[topic] = sequence.get(topic, 0) + 1
        return sequence[topic]

    try:
        writer = McapWriter(
            output, flush_interval_s=NO_TIME_FLUSH_S, chunk_size=chunk_size, compression=compression,
            zstd_level=zstd_level, write_behind=True,
        )
    except BaseException:
        _close(results)
        raise
    bar = Progress("convert", total=len(frames), unit="frames", stream=stream or sys.stderr, enabled=progress)
    try:
        for name, meta in sorted(listing.metadata.items()):
            writer.add_metadata(name, meta)
        for att in listing.attachments:
            writer.add_attachment(att.name, att.data, att.media_type, t_first)
        for tf in listing.transforms:
            writer.write(
                topics.TF_STATIC,
                fm.FRAME_TRANSFORM,
                fm.frame_transform(t_first, tf.parent, tf.child, tf.translation, tf.rotation_xyzw),
                t_first,
                sequence=seq(topics.TF_STATIC),
            )
        messages = listing.messages
        m_i = 0
        n_samples = 0

        def release(upto: int) -> None:
            nonlocal n_samples
            while pending and pending[0][0] <= upto:
                _, group = pending.popleft()
                anchor = group["anchor"]
                if (anchor, group["frames"][anchor]["timestamp_ns"]) in failed:
                    continue
                kept = {
                    s: ref for s, ref in group["frames"].items() if (s, ref["timestamp_ns"]) not in failed
                }
                out = dict(group, index=n_samples, frames=kept)
                writer.write(
                    topics.SAMPLES, SAMPLE_SCHEMA, out, out["timestamp_ns"], sequence=seq(topics.SAMPLES)
                )
                n_samples += 1

        for i, (frame, result) in enumerate(zip(frames, results, strict=True)):
            while m_i < len(messages) and messages[m_i].log_time_ns <= frame.timestamp_ns:
                m = messages[m_i]
                writer.write(m.topic, m.schema, m.payload, m.log_time_ns, sequence=seq(m.topic))
                m_i += 1
            if isinstance(result, Skipped):
                summary.skipped.append(result.reason)
                bad_frames.append(result.reason)
                failed.add((frame.sensor, frame.timestamp_ns))
            else:
                for kind, text in result.warnings:  # in frame order: the first frame that has one is named
                    if kind not in warned:
                        warned.add(kind)
                        warn(text, above=bar)
                for topic, schema, data, log_time in result.messages:
                    writer.write_raw(
                        topic,
                        schema,
                        fm.MESSAGE_ENCODING,
                        fm.SCHEMA_ENCODING,
                        schema_bytes(schema),
                        data,
                        log_time,
                        sequence=seq(topic),
                    )
                pose = frame_pose.get((frame.sensor, frame.timestamp_ns))
                if pose is not None:
                    writer.write(
                        topics.ground_truth_topic(frame.sensor),
                        fm.POSE_IN_FRAME,
                        fm.pose_in_frame(frame.timestamp_ns, topics.WORLD_FRAME, pose[0], pose[1]),
                        frame.timestamp_ns,
                        sequence=seq(topics.ground_truth_topic(frame.sensor)),
                    )
                summary.frames += 1
                summary.bytes_in += result.bytes_in
            release(i)
            if progress:  # the input's rate, labelled: the summary's MB/s is of the output
                bar.update(1, extra=f"read {summary.bytes_in / 1e6 / max(bar.elapsed, 1e-9):.1f} MB/s")
        release(len(frames))
        if summary.frames == 0:
            # Decided before the writer closes: closing would rename the partial file over an existing
            # output (with --force), which must stay as it was. The writer's abort below removes the partial.
            more = f" (and {len(bad_frames) - 1} more)" if len(bad_frames) > 1 else ""
            kept = " and the existing one is kept" if output.exists() else ""
            raise FormatError(f"{output}: every frame was bad ({len(bad_frames)} of {len(frames)}), so no "
                             f"file was written{kept}; the first: {bad_frames[0]}{more}")
        for m in messages[m_i:]:
            writer.write(m.topic, m.schema, m.payload, m.log_time_ns, sequence=seq(m.topic))
        summary.samples = n_samples
        summary.counts = dict(writer.counts)
        writer.close()
    except BaseException:
        _close(results)
        writer.abort()
        raise
    finally:
        if progress:
            bar.close()
    summary.bytes_out = output.stat().st_size
    summary.seconds = time.monotonic() - t_start
    return summary
