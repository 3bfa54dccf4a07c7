"""Where the scorer's per-sensor poses go: fused into every combination, written to MCAP, kept as tracks.

`EstimateSink` does it in the calling process; `SinkProcess` runs one in a spawned process, so that
the scorer's process spends its time in the network (on two cores the JSON, protobuf and MCAP work of
ten messages per sample took the network's GIL about 5 % of the time).
"""

from __future__ import annotations

import contextlib
import pickle
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from unloc_core.fusion import Fusion
from unloc_stream import topics
from unloc_stream.batch.report import Track
from unloc_stream.batch.samples import SampleGroup
from unloc_stream.errors import UnlocError
from unloc_stream.mcap import foxglove_msgs as fm

TRUTH_POSE_TOPIC = topics.ground_truth_topic("sample")

SensorPose = tuple[np.ndarray, np.ndarray, int]
"""One sensor's estimate of a sample: position (3,), quaternion x y z w (4,), the frame's time (ns)."""


@dataclass(frozen=True)
class Combination:
    """A named sensor set whose per-sensor poses are fused into one estimate."""

    name: str
    sensors: tuple[str, ...]


def pose_dict(position: np.ndarray, quat: np.ndarray) -> dict[str, dict[str, float]]:
    """A pose as the JSON schemas spell it."""
    return {
        "position": {"x": float(position[0]), "y": float(position[1]), "z": float(position[2])},
        "orientation": {"x": float(quat[0]), "y": float(quat[1]), "z": float(quat[2]), "w": float(quat[3])},
    }


@dataclass
class _TrackBuilder:
    """Rows of one combination, gathered as the batches are scored."""

    name: str
    stamps: list[int] = field(default_factory=list)
    index: list[int] = field(default_factory=list)
    t_true: list[np.ndarray] = field(default_factory=list)
    q_true: list[np.ndarray] = field(default_factory=list)
    t_est: list[np.ndarray] = field(default_factory=list)
    q_est: list[np.ndarray] = field(default_factory=list)

    def add(
        self, stamp: int, index: int, tt: np.ndarray, qt: np.ndarray, te: np.ndarray, qe: np.ndarray
    ) -> None:
        self.stamps.append(stamp)
        self.index.append(index)
        self.t_true.append(tt)
        self.q_true.append(qt)
        self.t_est.append(te)
        self.q_est.append(qe)

    def build(self) -> Track:
        n = len(self.stamps)

        def stack(rows: list[np.ndarray], width: int) -> np.ndarray:
            return np.stack(rows).astype(np.float64) if rows else np.zeros((0, width))

        return Track(
            self.name,
            np.asarray(self.stamps, dtype=np.int64).reshape(n),
            stack(self.t_true, 3),
            stack(self.q_true, 4),
            stack(self.t_est, 3),
            stack(self.q_est, 4),
            np.asarray(self.index, dtype=np.int64).reshape(n),
        )


class EstimateSink:
    """Fuse each sample's per-sensor poses into every combination with the Localizer's `Fusion`; write
    them beside the truth when `out_path` is given."""

    def __init__(self, out_path: Path | None, combos: Sequence[Combination], groups: Sequence[SampleGroup],
                 metadata: dict[str, str], model_id: str, fusion: Fusion | None = None,
                 frames_metadata: dict[str, str] | None = None) -> None:
        from unloc_stream.frames import METADATA, EstimateFrames
        from unloc_stream.mcap.writer import McapWriter

        self.fusion = fusion or Fusion()
        self.combos = list(combos)
        self.model_id = model_id
        self._groups = {g.index: g for g in groups}
        self._builders = {c.name: _TrackBuilder(c.name) for c in self.combos}
        self._writer = McapWriter(out_path) if out_path is not None else None
        self._frames = EstimateFrames(frames_metadata)
        if self._writer is not None:
            self._writer.add_metadata("unloc.score", metadata)
            if frames_metadata:
                self._writer.add_metadata(METADATA, frames_metadata)

    def add(self, index: int, poses: dict[str, SensorPose], latency_ms: float) -> None:
        """Record and write every combination of one sample."""
        group = self._groups[index]
        stamp = int(group.timestamp_ns)
        writer = self._writer
        if writer is not None:
            writer.write(topics.SAMPLES, "unloc.Sample", group.raw, stamp)
            writer.write(TRUTH_POSE_TOPIC, fm.POSE_IN_FRAME,
                         fm.pose_in_frame(stamp, group.frame_id, group.position.tolist(),
                                          group.orientation.tolist()), stamp)
            self._frames.write_truth(writer, stamp, group.frame_id, group.position, group.orientation)
        for combo in self.combos:
            used = [s for s in combo.sensors if s in poses]
            if not used:
                continue
            pos, quat = self.fusion.fuse(used, np.stack([poses[s][0] for s in used]),
                                         np.stack([poses[s][1] for s in used]))
            self._builders[combo.name].add(stamp, group.index, group.position, group.orientation, pos, quat)
            if writer is None:
                continue
            estimate = {
                "timestamp_ns": stamp,
                "frame_id": group.frame_id,
                "pose": pose_dict(pos, quat),
                "combination": combo.name,
                "sensors": [{"sensor": s, "timestamp_ns": int(poses[s][2])} for s in used],
                "model_id": self.model_id,
                "latency_ms": float(latency_ms),
                "sample_index": int(group.index),
            }
            writer.write(topics.estimate_topic(combo.name), "unloc.PoseEstimate", estimate, stamp)
            writer.write(topics.estimate_pose_topic(combo.name), fm.POSE_IN_FRAME,
                         fm.pose_in_frame(stamp, group.frame_id, pos.tolist(), quat.tolist()), stamp)
            self._frames.write_estimate(writer, stamp, combo.name, group.frame_id, pos, quat)

    def add_batch(self, rows: list[tuple[int, dict[str, SensorPose], float]]) -> None:
        """`add` for each (index, per-sensor poses, latency) of one batch."""
        for index, poses, latency_ms in rows:
            self.add(index, poses, latency_ms)

    def close(self) -> dict[str, Track]:
        """Finish the file (renamed from .partial) and return one track per combination."""
        if self._writer is not None:
            self._writer.close()
        return {name: b.build() for name, b in self._builders.items()}

    def abort(self) -> None:
        """Leave nothing behind."""
        if self._writer is not None:
            self._writer.abort()


class SinkProcess:
    """An `EstimateSink` in a spawned process: `add` sends a batch through a pipe, `close` returns the
    tracks; an error there (a full disk, say) is raised here at the next `add` or at `close`."""

    def __init__(self, out_path: Path | None, combos: Sequence[Combination], groups: Sequence[SampleGroup],
                 metadata: dict[str, str], model_id: str, fusion: Fusion | None = None,
                 frames_metadata: dict[str, str] | None = None) -> None:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(target=_serve, name="unloc-sink", daemon=True,
                                 args=(child, out_path, list(combos), list(groups), metadata, model_id,
                                       fusion, frames_metadata))
        self._proc.start()
        child.close()
        self._closed = False

    def _send(self, *msg: Any) -> None:
        if self._conn.poll():  # the sink reported an error early
            self._raise(self._recv())
        try:
            self._conn.send_bytes(pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL))
        except OSError:  # the process is gone: say why
            self._raise(self._recv())

    def _recv(self) -> tuple[Any, ...]:
        try:
            return pickle.loads(self._conn.recv_bytes())
        except (EOFError, OSError):
            self._proc.join(timeout=5)
            code = self._proc.exitcode
            return ("error", f"the estimate writer process ended unexpectedly (exit code {code})")

    @staticmethod
    def _raise(reply: tuple[Any, ...]) -> None:
        what = str(reply[1]) if reply[0] == "error" else f"estimate writer: unexpected reply {reply[0]!r}"
        raise UnlocError(what)

    def add_batch(self, rows: list[tuple[int, dict[str, SensorPose], float]]) -> None:
        """Hand one batch's samples (index, per-sensor poses, latency) to the sink process."""
        self._send("add", rows)

    def close(self) -> dict[str, Track]:
        """Finish the file in the sink process and return its tracks."""
        self._send("close")
        reply = self._recv()
        self._closed = True
        self._proc.join(timeout=10)
        if reply[0] != "tracks":
            self._raise(reply)
        return reply[1]

    def abort(self) -> None:
        """Discard the file and stop the process."""
        if not self._closed:
            self._closed = True
            with contextlib.suppress(OSError):  # the process may be gone already
                self._conn.send_bytes(pickle.dumps(("abort",)))
            self._proc.join(timeout=10)
            if self._proc.is_alive():
                self._proc.terminate()
        self._conn.close()


def _serve(conn: Any, out_path: Path | None, combos: list[Combination], groups: list[SampleGroup],
           metadata: dict[str, str], model_id: str, fusion: Fusion | None,
           frames_metadata: dict[str, str] | None = None) -> None:
    """The sink process: apply what arrives until `close` or `abort`."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the scorer decides when this process stops
    sink: EstimateSink | None = None
    try:
        sink = EstimateSink(out_path, combos, groups, metadata, model_id, fusion, frames_metadata)
        while True:
            try:
                msg = pickle.loads(conn.recv_bytes())
            except EOFError:  # the scorer is gone: leave nothing behind
                sink.abort()
                return
            if msg[0] == "add":
                sink.add_batch(msg[1])
            elif msg[0] == "close":
                conn.send_bytes(pickle.dumps(("tracks", sink.close()), protocol=pickle.HIGHEST_PROTOCOL))
                return
            else:
                sink.abort()
                return
    except UnlocError as exc:
        if sink is not None:
            sink.abort()
        conn.send_bytes(pickle.dumps(("error", str(exc))))
    except Exception as exc:
        if sink is not None:
            sink.abort()
        conn.send_bytes(pickle.dumps(("error", f"estimate writer: {type(exc).__name__}: {exc}")))
    finally:
        conn.close()
