"""Serve the running system to the Foxglove app over its WebSocket protocol (foxglove-sdk).

Every topic under the prefix becomes a Foxglove channel with the schema its publisher announces, and
its bytes are forwarded unchanged with their log time: sensor frames, ground truth, the worker's poses,
estimates and status. For each worker it also derives `/unloc/view/error/<name>`: the estimate's
position and rotation error against the ground-truth pose of its pacing frame, when the replayed file
carries ground truth.

The view keeps the newest message of every topic (all of /tf_static) and sends it to a client when it
subscribes: a client that subscribes after a topic's first (or only) message, or mid-drive, sees it at
once.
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

from unloc_stream.errors import UnlocError
from unloc_stream.replay import LATCHED_TOPICS, MAX_LATCHED
from unloc_stream.topics import key_to_topic
from unloc_stream.zenoh_wire import (
    SchemaInfo,
    WireTimes,
    declare_history_subscriber,
    fetch_schemas,
    is_schema_key,
)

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


def rotation_error_deg(q_a: np.ndarray, q_b: np.ndarray) -> float:
    """Angle (degrees) of the rotation between two unit quaternions (x, y, z, w)."""
    a = np.asarray(q_a, dtype=float) / np.linalg.norm(q_a)
    b = np.asarray(q_b, dtype=float) / np.linalg.norm(q_b)
    dot = float(np.clip(abs(np.dot(a, b)), 0.0, 1.0))
    return float(np.degrees(2.0 * np.arccos(dot)))


def _sink_id(client: Any) -> int:
    """The sink id of a WebSocket client, for `Channel.log(sink_id=...)`."""
    # foxglove-sdk 0.30 gives Python only the client id. The SDK numbers clients and sinks with two
    # counters from 1, taken one after the other as a client connects, so in the view's process, whose
    # only sinks are the server's clients, they agree (a test has two clients check it).
    sink = getattr(client, "sink_id", None)
    return int(sink if sink is not None else client.id)


def _subscription_listener(view: LiveView) -> Any:
    """A foxglove ServerListener that has the view send its kept messages to a client that subscribes."""
    from foxglove.websocket import ServerListener

    class Subscriptions(ServerListener):
        def on_subscribe(self, client: Any, channel: Any) -> None:
            view.subscribe(str(channel.topic), _sink_id(client))

    return Subscriptions()


class LiveView:
    """Forward Zenoh traffic to a Foxglove WebSocket server until `stop` is set."""

    def __init__(self, session: Any, prefix: str, host: str = "127.0.0.1", port: int = 8765) -> None:
        self.session = session
        self.prefix = prefix.rstrip("/")
        self.host = host
        self.port = port
        self.forwarded = 0
        self._queue: queue.Queue[_Incoming] = queue.Queue(maxsize=4096)
        self._channels: dict[str, Any] = {}
        self._schemas: dict[str, SchemaInfo] = {}
        self._last_try: dict[str, float] = {}
        self._truth: dict[str, OrderedDict[int, tuple[np.ndarray, np.ndarray]]] = {}
        self._pending: list[tuple[str, dict[str, Any]]] = []
        # The newest message of each topic (all of /tf_static), sent to a client when it subscribes.
        self._kept: dict[str, deque[tuple[bytes, int]]] = {}
        self._kept_lock = threading.Lock()
        self.dropped = 0
        self.server: Any = None

    def _on_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        if is_schema_key(self.prefix, key):
            try:
                info = SchemaInfo.unpack(sample.payload.to_bytes())
            except Exception:
                return
            self._schemas.setdefault(info.topic, info)
            return
        try:
            topic = key_to_topic(key, self.prefix)
            att = sample.attachment
            times = WireTimes.unpack(att.to_bytes() if att is not None else None)
        except ValueError:
            return
        try:
            self._queue.put_nowait(_Incoming(topic, sample.payload.to_bytes(), times))
        except queue.Full:
            self.dropped += 1

    def run(self, stop: threading.Event, on_ready: Callable[[], None] | None = None) -> int:
        """Serve until stopped; the number of messages forwarded."""
        import foxglove

        self._context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name="unloc", host=self.host, port=self.port,
                                                context=self._context,
                                                server_listener=_subscription_listener(self))
        except Exception as exc:
            why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise UnlocError(f"view: cannot serve on {self.host}:{self.port}: {why}") from exc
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
                self._forward(item)
        finally:
            sub.undeclare()
            self.server.stop()
        return self.forwarded

    def subscribe(self, topic: str, sink: int) -> None:
        """A client subscribed to `topic`: send it the kept messages (the SDK sends it every new one)."""
        with self._kept_lock:
            kept = list(self._kept.get(topic, ()))
        chan = self._channels.get(topic)
        if chan is None:  # subscribed in the moment the channel was made: nothing kept yet
            return
        for data, log_time in kept:
            chan.log(data, log_time=log_time, sink_id=sink)

    def _publish(self, topic: str, chan: Any, data: bytes, log_time: int) -> None:
        """Send a message to the topic's subscribers and keep it for those that subscribe later."""
        with self._kept_lock:
            kept = self._kept.get(topic)
            if kept is None:
                kept = self._kept[topic] = deque(maxlen=MAX_LATCHED if topic in LATCHED_TOPICS else 1)
            kept.append((data, log_time))
        chan.log(data, log_time=log_time)
        self.forwarded += 1

    def _channel(self, topic: str) -> Any:
        import foxglove

        chan = self._channels.get(topic)
        if chan is not None:
            return chan
        info = self._schemas.get(topic)
        if info is None:
            now = time.monotonic()
            if now - self._last_try.get(topic, -1e9) < 1.0:
                return None
            self._last_try[topic] = now
            info = fetch_schemas(self.session, self.prefix, topic, timeout_s=1.0).get(topic)
            if info is None:
                return None
            self._schemas[topic] = info
        schema = foxglove.Schema(name=info.schema_name, encoding=info.schema_encoding, data=info.schema_data)
        chan = foxglove.Channel(topic, schema=schema, message_encoding=info.message_encoding,
                                context=self._context)
        self._channels[topic] = chan
        return chan

    def _forward(self, item: _Incoming) -> None:
        chan = self._channel(item.topic)
        if chan is None:
            return
        self._publish(item.topic, chan, item.data, item.times.log_time_ns)
        if item.topic.startswith(GT_PREFIX):
            self._keep_truth(item)
        elif item.topic.startswith(ESTIMATE_PREFIX):
            try:
                estimate = json.loads(item.data)
            except ValueError:
                return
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
            found = self._truth_for(est)
            if found is None:
                still.append((worker, est))
                continue
            gt_topic, (gt_pos, gt_quat) = found
            pos = est["pose"]["position"]
            ori = est["pose"]["orientation"]
            t_err = float(np.linalg.norm(np.array([pos["x"], pos["y"], pos["z"]]) - gt_pos))
            r_err = rotation_error_deg(np.array([ori["x"], ori["y"], ori["z"], ori["w"]]), gt_quat)
            self._log_error(worker, {
                "timestamp_ns": int(est["timestamp_ns"]), "worker": worker,
                "combination": str(est.get("combination", "")), "ground_truth_topic": gt_topic,
                "translation_error_m": t_err, "rotation_error_deg": r_err,
                "latency_ms": float(est.get("latency_ms", 0.0)),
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
        import foxglove

        topic = ERROR_PREFIX + worker
        chan = self._channels.get(topic)
        if chan is None:
            chan = foxglove.Channel(topic, schema=ERROR_SCHEMA, context=self._context)
            self._channels[topic] = chan
        self._publish(topic, chan, json.dumps(obj).encode(), obj["timestamp_ns"])


def log_line(view: LiveView) -> str:
    """Where to point the Foxglove app."""
    url = f"ws://{view.host}:{view.server.port if view.server else view.port}"
    return f"view: serving on {url} (Foxglove: Open connection -> Foxglove WebSocket -> {url})"

