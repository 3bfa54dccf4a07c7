"""Serve the running system to the Foxglove app over its WebSocket protocol (foxglove-sdk).

Every topic under the prefix becomes a Foxglove channel with the schema its publisher announces, and
its bytes are forwarded unchanged with their log time: sensor frames, ground truth, the worker's poses,
estimates and status. For each worker it also derives `/unloc/view/error/<name>`: the estimate's
position and rotation error against the ground-truth pose of its pacing frame, when the replayed file
carries ground truth.

The view keeps the newest message of every topic (all of /tf_static) and sends it to a client when it
subscribes: a client that subscribes after a topic's first (or only) message, or mid-drive, sees it at
once. Until a topic's first subscription, within YOUNG_S of its first message, it keeps all of them: a
client connected when the channel appears gets the messages that went by before its subscription came
(the first /tf poses of a drive, say), not only the newest.

The WebSocket server is the project's own (foxglove_ws.py): it accepts only local browser origins and
the Foxglove app's by default, so a web page the user opens cannot read the live stream. A topic is
shown with its own publisher's schema (SchemaBook), and a malformed message is counted, not fatal.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from unloc_stream.live.replay import LATCHED_TOPICS, MAX_LATCHED
from unloc_stream.live.wire import (
    SchemaBook,
    SchemaInfo,
    WireTimes,
    declare_history_subscriber,
    fetch_schema_offers,
    is_schema_key,
    parse_encoding,
    sample_source,
)
from unloc_stream.topics import key_to_topic

GT_PREFIX = "/ground_truth/"
ESTIMATE_PREFIX = "/unloc/estimate/"
ERROR_PREFIX = "/unloc/view/error/"
GT_KEEP = 4096
PENDING_KEEP = 256

ERROR_SCHEMA = {
    "title": "unloc.view.PoseError",
    "type": "object",
    "properties": {
        "timestamp_ns": {"type": "integer"},
        "worker": {"type": "string"},
        "combination": {"type": "string"},
        "ground_truth_topic": {"type": "string"},
        "translation_error_m": {"type": "number"},
        "rotation_error_deg": {"type": "number"},
        "latency_ms": {"type": "number"},
    },
}


@dataclass(frozen=True)
class _Incoming:
    topic: str
    data: bytes
    times: WireTimes
    encoding: tuple[str, str] | None = None
    source: str | None = None


def rotation_error_deg(q_a: np.ndarray, q_b: np.ndarray) -> float:
    """Angle (degrees) of the rotation between two unit quaternions (x, y, z, w)."""
    a = np.asarray(q_a, dtype=float) / np.linalg.norm(q_a)
    b = np.asarray(q_b, dtype=float) / np.linalg.norm(q_b)
    dot = float(np.clip(abs(np.dot(a, b)), 0.0, 1.0))
    return float(np.degrees(2.0 * np.arccos(dot)))


YOUNG_S = 1.0
"""How long after a topic's first message all its messages are kept for its first subscriber."""


class LiveView:
    """Forward Zenoh traffic to a Foxglove WebSocket server until `stop` is set."""

    def __init__(self, session: Any, prefix: str, host: str = "127.0.0.1", port: int = 8765,
                 allowed_origins: list[str] | None = None) -> None:
        self.session = session
        self.prefix = prefix.rstrip("/")
        self.host = host
        self.port = port
        self.allowed_origins = allowed_origins
        self.forwarded = 0
        self._queue: queue.Queue[_Incoming] = queue.Queue(maxsize=4096)
        self._channels: dict[str, int] = {}
        self.book = SchemaBook()
        self._last_try: dict[str, float] = {}
        self._truth: dict[str, OrderedDict[int, tuple[np.ndarray, np.ndarray]]] = {}
        self._pending: list[tuple[str, dict[str, Any]]] = []
        # The newest message of each topic (all of /tf_static), sent to a client when it subscribes.
        self._kept: dict[str, deque[tuple[bytes, int]]] = {}
        self._young: dict[str, float] = {}  # topic -> arrival of its first message, until it settles
        self._kept_lock = threading.Lock()
        self.dropped = 0
        self.bad = 0
        self.server: Any = None

    def _on_sample(self, sample: Any) -> None:
        try:
            key = str(sample.key_expr)
            if is_schema_key(self.prefix, key):
                info = SchemaInfo.unpack(sample.payload.to_bytes())
                if key == f"{self.prefix}/_schema{info.topic}":
                    self.book.offer(info, sample_source(sample))
                return
            topic = key_to_topic(key, self.prefix)
            att = sample.attachment
            times = WireTimes.unpack(att.to_bytes() if att is not None else None)
            encoding = parse_encoding(str(sample.encoding))
            item = _Incoming(topic, sample.payload.to_bytes(), times, encoding, sample_source(sample))
        except Exception:  # a peer's malformed sample (attachment, encoding, schema): counted, not shown
            self.bad += 1
            return
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def run(self, stop: threading.Event, on_ready: Callable[[], None] | None = None) -> int:
        """Serve until stopped; the number of messages forwarded."""
        from unloc_stream.live.foxglove_ws import FoxgloveServer

        self.server = FoxgloveServer(self.host, self.port, "unloc", self.allowed_origins,
                                     on_subscribe=self.kept).start()
        # A history subscriber: a view opened after the replay started still gets /tf_static.
        sub = declare_history_subscriber(self.session, f"{self.prefix}/**", self._on_sample)
        if on_ready is not None:
            on_ready()
        try:
            while not stop.is_set():
                try:
                    item = self._queue.get(timeout=0.1)
                except queue.Empty:
                    continue
                try:
                    self._forward(item)
                except Exception:  # a message that parses but makes no sense (an estimate without pose)
                    self.bad += 1
        finally:
            sub.undeclare()
            self.server.stop()
        return self.forwarded

    def kept(self, topic: str) -> list[tuple[bytes, int]]:
        """The kept messages of a topic, which a client that subscribes gets first."""
        with self._kept_lock:
            kept = list(self._kept.get(topic, ()))
            self._settle(topic)
            return kept

    def _settle(self, topic: str) -> None:
        """From now on keep only the topic's newest message (all of a latched topic's); the lock is held."""
        self._young.pop(topic, None)
        kept = self._kept.get(topic)
        if kept is not None and kept.maxlen != 1 and topic not in LATCHED_TOPICS:
            self._kept[topic] = deque(list(kept)[-1:], maxlen=1)

    def _publish(self, topic: str, chan: int, data: bytes, log_time: int) -> None:
        """Send a message to the topic's subscribers and keep it for those that subscribe later."""
        with self._kept_lock:
            kept = self._kept.get(topic)
            now = time.monotonic()
            if kept is None:
                kept = self._kept[topic] = deque(maxlen=MAX_LATCHED)
                self._young[topic] = now
            kept.append((data, log_time))
            if topic in self._young and now - self._young[topic] > YOUNG_S:
                self._settle(topic)
        self.server.log(chan, data, log_time)
        self.forwarded += 1

    def _channel(self, item: _Incoming) -> int | None:
        """The channel of the item's topic, with its publisher's schema; None when the item does not fit
        the topic's schema, or no schema is known yet (asked for at most once a second)."""
        topic = item.topic
        enc, name = item.encoding or ("", "")
        info = self.book.choose(topic, enc, name, item.source)
        if info is None and topic not in self.book.chosen:
            now = time.monotonic()
            if now - self._last_try.get(topic, -1e9) < 1.0:
                return None
            self._last_try[topic] = now
            for source, offered in fetch_schema_offers(self.session, self.prefix, topic, timeout_s=1.0):
                self.book.offer(offered, source)
            info = self.book.choose(topic, enc, name, item.source)
        if info is None:
            return None
        chan = self._channels.get(topic)
        if chan is None:
            chan = self._channels[topic] = self.server.add_channel(
                topic, info.message_encoding, info.schema_name, info.schema_encoding, info.schema_data)
        return chan

    def _forward(self, item: _Incoming) -> None:
        chan = self._channel(item)
        if chan is None:
            return
        self._publish(item.topic, chan, item.data, item.times.log_time_ns)
        if item.topic.startswith(GT_PREFIX):
            self._keep_truth(item)
        elif item.topic.startswith(ESTIMATE_PREFIX):
            try:
                estimate = json.loads(item.data)
            except (ValueError, RecursionError):
                return
            if isinstance(estimate, dict):
                self._pending.append((item.topic[len(ESTIMATE_PREFIX):], estimate))
                del self._pending[:-PENDING_KEEP]
        self._match_pending()

    def _keep_truth(self, item: _Incoming) -> None:
        from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

        try:
            msg = PoseInFrame.FromString(item.data)
        except Exception:
            return
        p, q = msg.pose.position, msg.pose.orientation
        sensor = item.topic[len(GT_PREFIX):]
        table = self._truth.setdefault(sensor, OrderedDict())
        table[item.times.log_time_ns] = (np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w]))
        while len(table) > GT_KEEP:
            table.popitem(last=False)

    def _match_pending(self) -> None:
        if not self._pending:
            return
        still = []
        for worker, est in self._pending:
            try:
                found = self._truth_for(est)
                if found is None:
                    still.append((worker, est))
                    continue
                gt_topic, (gt_pos, gt_quat) = found
                pos = est["pose"]["position"]
                ori = est["pose"]["orientation"]
                t_err = float(np.linalg.norm(np.array([pos["x"], pos["y"], pos["z"]], dtype=float) - gt_pos))
                r_err = rotation_error_deg(np.array([ori["x"], ori["y"], ori["z"], ori["w"]], dtype=float),
                                           gt_quat)
                latency = float(est.get("latency_ms", 0.0))
            except (KeyError, TypeError, ValueError, AttributeError):  # not an unloc.PoseEstimate
                self.bad += 1
                continue
            if not (np.isfinite(t_err) and np.isfinite(r_err)):
                self.bad += 1
                continue
            self._log_error(worker, {
                "timestamp_ns": int(est["timestamp_ns"]), "worker": worker,
                "combination": str(est.get("combination", "")), "ground_truth_topic": gt_topic,
                "translation_error_m": t_err, "rotation_error_deg": r_err,
                "latency_ms": latency,
            })
        self._pending = still

    def _truth_for(self, est: dict[str, Any]) -> tuple[str, tuple[np.ndarray, np.ndarray]] | None:
        """The ground truth of the estimate's pacing frame (the sensor whose frame time is the estimate's)."""
        t = int(est.get("timestamp_ns", -1))
        for used in est.get("sensors", []):
            if int(used.get("timestamp_ns", -2)) != t:
                continue
            table = self._truth.get(str(used.get("sensor")))
            if table is not None and t in table:
                return GT_PREFIX + str(used["sensor"]), table[t]
        return None

    def _log_error(self, worker: str, obj: dict[str, Any]) -> None:
        topic = ERROR_PREFIX + worker
        chan = self._channels.get(topic)
        if chan is None:
            chan = self._channels[topic] = self.server.add_channel(
                topic, "json", str(ERROR_SCHEMA["title"]), "jsonschema", json.dumps(ERROR_SCHEMA).encode())
        self._publish(topic, chan, json.dumps(obj).encode(), obj["timestamp_ns"])


def log_line(view: LiveView) -> str:
    """Where to point the Foxglove app."""
    url = f"ws://{view.host}:{view.server.port if view.server else view.port}"
    return f"view: serving on {url} (Foxglove: Open connection -> Foxglove WebSocket -> {url})"

