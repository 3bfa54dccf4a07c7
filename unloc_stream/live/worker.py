"""The live localization worker: on-demand sensors over Zenoh, freshness and liveliness, the control plane.

Each sensor key has a subscriber with a RingChannel(1), drained by one receiver thread that hands the
newest sample to the loop at once, so the worker only ever works on a sensor's newest frame. A
prediction runs when a new frame of the pacing sensor arrives (`pace`, default the fastest selected
sensor alive) with the newest fresh frame of every other selected sensor; the estimate carries the
pacing frame's time. A sensor is alive while its publisher's liveliness token exists (when it has
one) and its newest frame is younger than its max age; it is left out otherwise and taken back when
it returns. Malformed payloads are counted and skipped.
"""

from __future__ import annotations

import contextlib
import json
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from unloc_core.sensors import Modality, SensorSet
from unloc_stream.errors import NetworkError
from unloc_stream.frames import Geographic, estimate_fix, frame_geographic
from unloc_stream.rig import Rig, default_rig, default_sensors, known_sensors
from unloc_stream.topics import (
    TF,
    WORLD_FRAME,
    estimate_fix_topic,
    estimate_frame,
    estimate_pose_topic,
    estimate_topic,
    sensor_topic,
    topic_to_key,
    worker_status_topic,
)

MAX_AGE_CAP_S = 0.8
MAX_AGE_FLOOR_S = 0.3
MAX_AGE_PERIODS = 5
STATUS_PERIOD_S = 1.0
LATENCY_WINDOW = 2000
MAX_COUNT_GAP = 1_000_000
"""The most frames a publisher's count may skip at once and count as skipped (14 hours at 20 Hz)."""
MAX_REQUEST_BYTES = 64 * 1024
"""A control request (a msgpack map naming a few sensors) larger than this is refused unread."""
MAX_REQUEST_SENSORS = 64
DUPLICATE_CHECK_S = 1.0
DUPLICATE_CHECK_TRIES = 3
DUPLICATE_RETRY_S = 0.3
"""How long a starting worker waits for the answer whether a worker of its name holds the token."""
DUPLICATE_RACE_S = 10.0
"""Within this time of its start, a worker that sees another of its name that started earlier stops; later
it only warns (a peer's token alone must not stop a worker that runs)."""
STATUS_CACHE_S = 0.05
"""The status queryable answers from a status at most this old, so a flood of requests costs little."""


def worker_token_key(prefix: str, name: str) -> str:
    """The liveliness key a running worker holds (the pipeline and `unloc sensors` look for it)."""
    return f"{prefix.rstrip('/')}/worker/{name}"


def instance_token_key(prefix: str, name: str, started_ns: int, zid: str) -> str:
    """A second token a worker holds, naming its start time and session: of two workers of one name
    that see each other, the later one stops."""
    return f"{worker_token_key(prefix, name)}/instance/{started_ns:020d}-{zid}"


def sensors_key(prefix: str, name: str) -> str:
    """The worker's sensors queryable (unloc.SensorsRequest -> unloc.SensorsReply, msgpack)."""
    return f"{prefix.rstrip('/')}/worker/{name}/sensors"


def status_key(prefix: str, name: str) -> str:
    """The worker's status queryable (unloc.StatusRequest -> unloc.WorkerStatus, msgpack)."""
    return f"{prefix.rstrip('/')}/worker/{name}/status"


def nominal_rates() -> dict[str, float]:
    """Nominal sensor rates (Hz): the default rig's (unloc_stream.rig, from schemas/topics.json)."""
    return default_rig().rates()


def worker_rig(rig: Rig | None, names: tuple[str, ...], sensors: SensorSet | None) -> Rig:
    """The rig a worker runs with: the drive's (`rig`), else the default rig; a sensor of the model
    (`names`, with their modalities in `sensors`) that the rig lacks is added on the topic of its name with
    no nominal rate (the default rig's entry where it has one)."""
    from unloc_stream.rig import SensorSpec

    base = rig or default_rig()
    have = set(base.names())
    fallback = {s.name: s for s in default_rig().sensors}
    extra = []
    for name in names:
        if name not in have:
            modality = str(sensors.modality_of(name)) if sensors is not None and name in sensors else ""
            extra.append(fallback.get(name) or SensorSpec(name, modality, sensor_topic(name), 0.0, name))
    return Rig((*base.sensors, *extra))


@dataclass(frozen=True)
class Estimate:
    """What a predictor returns for one set of frames: T_world_vehicle."""

    position: np.ndarray
    orientation_xyzw: np.ndarray


class Predictor:
    """The model behind the worker: a Localizer from a checkpoint (or any object with the same calls)."""

    def __init__(self, localizer: Any, model_id: str, sensors: tuple[str, ...], fusion: str = "",
                 sensor_set: SensorSet | None = None, rig: Rig | None = None) -> None:
        self.localizer = localizer
        self.model_id = model_id
        self.sensors = sensors
        self.fusion = fusion
        self.sensor_set = sensor_set
        """The model's sensors with their modalities (None: the default rig's)."""
        self.rig = rig
        """The rig the model was trained on (its checkpoint's), None where it records none."""
        self.frame_id = WORLD_FRAME
        """The frame of the checkpoint's training poses, which its estimates are in (`map` unless it says)."""
        self.geo: Geographic | None = None
        """That map's UTM origin, where the checkpoint records one: estimates go out as LocationFix too."""

    @staticmethod
    def from_checkpoint(path: Path, device: str = "cpu", fusion: str = "auto", refine: str = "auto"
                        ) -> Predictor:
        """Load a checkpoint with the model engineer's Localizer (`fusion`: unloc_core.fusion's modes;
        `refine`: unloc_core.localizer.REFINE_MODES)."""
        from unloc_core.localizer import Localizer

        loc = Localizer.from_checkpoint(path, device=device, fusion=fusion, refine=refine,
                                        legacy=default_sensors())
        model_id = str(getattr(loc, "model_id", "") or "unknown")
        recorded = loc.meta.get("rig")
        rig = Rig.from_dict(recorded, f"{path}: meta") if recorded is not None else None
        pred = Predictor(loc, model_id, loc.sensors, loc.fusion.describe(None, loc.sensor_set.labels()),
                         loc.sensor_set, rig)
        frame = loc.meta.get("frame") or {}
        pred.frame_id = str(frame.get("frame_id") or WORLD_FRAME)
        pred.geo = frame_geographic(frame)
        return pred

    def warm_up(self) -> float:
        """One prediction from dummy frames before the first real one (`Localizer.warm_up`); seconds."""
        start = time.perf_counter()
        self.localizer.warm_up()
        return time.perf_counter() - start

    def predict(self, frames: dict[str, Any], pace: str) -> Estimate:
        """The fused pose from the given frames."""
        pred = self.localizer.predict(frames, sensors=list(frames), pace=pace)
        fused = pred.fused
        return Estimate(np.asarray(fused.position, dtype=float),
                        np.asarray(fused.orientation_xyzw, dtype=float))


@dataclass
class SensorState:
    """Everything the worker knows about one sensor."""

    sensor: str
    nominal_hz: float
    """The rig's nominal rate; 0: unknown (the observed frame intervals alone set the max age)."""
    frames_in: int = 0
    frames_used: int = 0
    dropped_stale: int = 0
    bad_payloads: int = 0
    skipped: int = 0
    skipped_total: int = 0
    first_count: int | None = None
    used_counted_ns: int | None = None
    stale_counted_ns: int | None = None
    last_frame_ns: int | None = None
    last_arrival: float | None = None
    last_count: int | None = None
    token: bool | None = None
    frame: Any = None
    frame_ns: int = 0
    frame_arrival: float = 0.0
    intervals: deque[float] = field(default_factory=lambda: deque(maxlen=20))
    transport_ms: deque[float] = field(default_factory=lambda: deque(maxlen=LATENCY_WINDOW))

    def max_age_s(self, override: float | None) -> float:
        """How old the newest frame may be (wall clock) before the sensor counts as stopped."""
        if override is not None:
            return override
        period = 1.0 / self.nominal_hz if self.nominal_hz > 0 else 0.0
        if len(self.intervals) >= 3:
            period = max(period, float(np.median(self.intervals)))
        elif period == 0.0:
            return MAX_AGE_CAP_S
        return float(np.clip(MAX_AGE_PERIODS * period, MAX_AGE_FLOOR_S, MAX_AGE_CAP_S))

    def alive(self, now: float, override: float | None) -> bool:
        """Token present (when the publisher has one) and a frame younger than the max age."""
        if self.token is False or self.last_arrival is None:
            return False
        return now - self.last_arrival <= self.max_age_s(override)


@dataclass
class WorkerOptions:
    """The worker's settings (the command line of `unloc localize`)."""

    prefix: str
    name: str = "worker"
    sensors: tuple[str, ...] | None = None
    pace: str | None = None
    max_age_s: float | None = None
    status_period_s: float = STATUS_PERIOD_S
    ros2_domain: int | None = None
    """Also publish the estimates for ROS 2 nodes (rmw_zenoh) in this domain; None: not."""
    ros2_topic: str = "/unloc/pose"
    rig: Rig | None = None
    """The drive's rig (topics and nominal rates of its sensors); None: the model's, else the default."""


def _decode_sample(sensor: str, data: bytes, encoding: str, log_time_ns: int, topic: str | None = None,
                   modality: Modality | None = None) -> Any:
    """Payload bytes -> unloc_core frame, through the MCAP layer's decoder and the converter's to_frame."""
    from unloc_stream.live.wire import parse_encoding
    from unloc_stream.mcap.reader import RawMessage, decode
    from unloc_stream.sensor_frames import to_frame

    message_encoding, schema_name = parse_encoding(encoding)
    msg = RawMessage(topic or sensor_topic(sensor), schema_name, message_encoding, message_encoding,
                     log_time_ns, log_time_ns, 0, data)
    return to_frame(sensor, decode(msg), modality)


class Worker:
    """Run with `run(stop)`; `status()` and `handle_sensors_request()` are also its queryables."""

    def __init__(self, session: Any, predictor: Predictor, opts: WorkerOptions,
                 decode: Callable[..., Any] | None = None) -> None:
        self.session = session
        self.predictor = predictor
        self.opts = opts
        self.prefix = opts.prefix.rstrip("/")
        self._lock = threading.Lock()
        model_set: SensorSet | None = getattr(predictor, "sensor_set", None)
        self.rig = worker_rig(opts.rig or getattr(predictor, "rig", None), tuple(predictor.sensors),
                              model_set)
        self.known = known_sensors(model_set)
        rates, self.topics = self.rig.rates(), self.rig.topics()
        self.states = {s: SensorState(s, rates.get(s, 0.0)) for s in self.rig.names()}
        self.topic_sensor = {topic: s for s, topic in self.topics.items()}
        known = tuple(s for s in predictor.sensors if s in self.states) or self.rig.names()
        self.model_sensors = known
        modality = {s.name: Modality(s.modality) for s in self.rig.sensors if s.modality in tuple(Modality)}
        self._decode = decode or (lambda sensor, data, encoding, t: _decode_sample(
            sensor, data, encoding, t, self.topics[sensor], modality.get(sensor)))
        self.selected: tuple[str, ...] = tuple(opts.sensors) if opts.sensors else known
        self.pace = opts.pace
        self.estimates = 0
        self.predictions_skipped = 0
        self.predictions_failed = 0
        self.latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._clock: tuple[int, float] | None = None  # the newest frame's time (ns) and its arrival
        self.started = time.monotonic()
        self.state = "starting"
        self.message = "starting"
        self._status_cache: tuple[float, bytes] | None = None
        self.duplicate: str | None = None
        """Why this worker stopped: another of its name, started earlier, runs under the prefix."""
        self.duplicate_seen: str | None = None

    # ----- control plane -------------------------------------------------------------------------

    def handle_sensors_request(self, request: dict[str, Any] | None) -> dict[str, Any]:
        """unloc.SensorsRequest -> unloc.SensorsReply; a set with an unknown name changes nothing."""
        with self._lock:
            current = list(self.selected)
        if not request or request.get("op", "get") == "get":
            return {"ok": True, "sensors": current}
        if request.get("op") != "set" or not isinstance(request.get("sensors"), list):
            return {"ok": False, "sensors": current,
                    "error": "request must be {op: get} or {op: set, sensors: [names]}"}
        if len(request["sensors"]) > MAX_REQUEST_SENSORS or not all(
                isinstance(n, str) and len(n) <= 64 for n in request["sensors"]):
            return {"ok": False, "sensors": current,
                    "error": f"sensors must be at most {MAX_REQUEST_SENSORS} names (strings of at most 64 "
                             f"characters)"}
        names = list(request["sensors"])
        resolved: list[str] = []
        unknown: list[str] = []
        for name in names:
            try:
                sensor = self.known.resolve(name)
            except ValueError:
                unknown.append(name)
                continue
            if sensor not in self.model_sensors:
                unknown.append(name)
            elif sensor not in resolved:
                resolved.append(sensor)
        if unknown:
            return {"ok": False, "sensors": current, "unknown": unknown,
                    "error": f"unknown sensor(s) {', '.join(unknown)}; this model knows "
                             f"{', '.join(self.model_sensors)}"}
        if not resolved:
            return {"ok": False, "sensors": current, "error": "empty sensor list"}
        with self._lock:
            self.selected = tuple(resolved)
        return {"ok": True, "sensors": list(resolved)}

    def status(self) -> dict[str, Any]:
        """The unloc.WorkerStatus map (same content on the status topic and the queryable)."""
        now = time.monotonic()
        with self._lock:
            selected = list(self.selected)
            per = {}
            alive = []
            for s, st in self.states.items():
                is_alive = st.alive(now, self.opts.max_age_s)
                if is_alive:
                    alive.append(s)
                if st.frames_in or s in selected:
                    per[s] = {"frames_in": st.frames_in, "frames_used": st.frames_used,
                              "dropped_stale": st.dropped_stale, "bad_payloads": st.bad_payloads,
                              "alive": is_alive}
                    if st.last_frame_ns is not None:  # absent before the first frame (no nulls: viewers)
                        per[s]["last_frame_ns"] = st.last_frame_ns
            lat = np.asarray(self.latencies, dtype=float)
            latency: dict[str, Any] = {"count": int(lat.size)}
            if lat.size:
                latency.update(p50=float(np.percentile(lat, 50)), p95=float(np.percentile(lat, 95)))
            extra = {"fusion": self.predictor.fusion} if self.predictor.fusion else {}
            return {"name": self.opts.name, "model_id": self.predictor.model_id, **extra,
                    "timestamp_ns": time.time_ns(), "uptime_s": round(now - self.started, 3),
                    "sensors_selected": selected, "sensors_alive": alive, "sensors": per,
                    "estimates_published": self.estimates, "predictions_skipped": self.predictions_skipped,
                    "latency_ms": latency, "state": self.state,
                    "message": self.message + (f"; {self.duplicate_seen}" if self.duplicate_seen else "")}

    def transport_summary(self) -> dict[str, dict[str, Any]]:
        """Per sensor: publish -> receive latency (ms), frames replaced unseen, and those before the first."""
        out = {}
        with self._lock:
            for s, st in self.states.items():
                if not st.frames_in:
                    continue
                lat = np.asarray(st.transport_ms, dtype=float)
                out[s] = {"p50": float(np.percentile(lat, 50)) if lat.size else None,
                          "p99": float(np.percentile(lat, 99)) if lat.size else None,
                          "count": int(lat.size), "ring_skipped": st.skipped_total,
                          "before_first": (st.first_count or 1) - 1}
        return out

    def _on_sensors_query(self, query: Any) -> None:
        from unloc_stream.live.wire import exception_text

        try:
            try:
                payload = query.payload.to_bytes() if query.payload else b""
                if len(payload) > MAX_REQUEST_BYTES:
                    raise ValueError(f"request of {len(payload)} bytes (at most {MAX_REQUEST_BYTES})")
                request = msgpack.unpackb(payload, raw=False) if payload else None
                if request is not None and not isinstance(request, dict):
                    raise ValueError("request is not a msgpack map")
                reply = self.handle_sensors_request(request)
            except Exception as exc:
                why = exception_text(exc)
                reply = {"ok": False, "sensors": list(self.selected), "error": f"bad request: {why}"}
            query.reply(sensors_key(self.prefix, self.opts.name), msgpack.packb(reply))
        except Exception as exc:  # a reply that cannot go (the querier left): nothing to answer
            print(f"localize: a sensors request was not answered: {exception_text(exc)}", file=sys.stderr)

    def _on_status_query(self, query: Any) -> None:
        from unloc_stream.live.wire import exception_text

        try:
            now = time.monotonic()
            cached = self._status_cache
            if cached is None or now - cached[0] > STATUS_CACHE_S:
                cached = self._status_cache = (now, msgpack.packb(self.status()))
            query.reply(status_key(self.prefix, self.opts.name), cached[1])
        except Exception as exc:
            print(f"localize: a status request was not answered: {exception_text(exc)}", file=sys.stderr)

    def _on_liveliness(self, sample: Any) -> None:
        import zenoh

        topic = "/" + str(sample.key_expr)[len(self.prefix) + 1:]
        sensor = self.topic_sensor.get(topic)
        if sensor is not None:
            with self._lock:
                self.states[sensor].token = sample.kind == zenoh.SampleKind.PUT

    # ----- data plane ----------------------------------------------------------------------------

    def _receive(self, sensor: str, sample: Any, now: float, wall: float, replaced: int = 0) -> bool:
        """Account for one arrived sample (`replaced`: samples of the sensor the inbox replaced with newer
        ones since the loop last took one); True when it is a new decoded frame of a selected sensor."""
        from unloc_stream.live.wire import WireTimes, sample_age_ms

        st = self.states[sensor]
        st.frames_in += 1
        age = sample_age_ms(sample, wall)
        if age is not None:
            st.transport_ms.append(age)
        try:
            times = WireTimes.unpack(sample.attachment.to_bytes() if sample.attachment is not None else None)
        except ValueError as exc:
            self._bad(st, f"attachment: {exc}")
            return False
        if times.count is not None:
            # Samples replaced by newer ones before the worker took them.
            if st.last_count is None:
                # Samples the inbox replaced before the first one taken arrived after the subscription.
                st.first_count = times.count - replaced
                st.skipped += replaced
                st.skipped_total += replaced
            elif st.last_count + 1 < times.count <= st.last_count + 1 + MAX_COUNT_GAP:
                st.skipped += times.count - st.last_count - 1
                st.skipped_total += times.count - st.last_count - 1
            # A count that goes back, or jumps further than MAX_COUNT_GAP, is a counter that started
            # again (a new publisher, or a peer's garbage): it starts a new sequence, nothing is skipped.
            st.last_count = times.count
        if st.last_arrival is not None:
            st.intervals.append(now - st.last_arrival)
        st.last_arrival = now
        st.last_frame_ns = times.log_time_ns
        self._clock = (times.log_time_ns, now)
        if sensor not in self.selected:
            return False
        try:
            frame = self._decode(sensor, sample.payload.to_bytes(), str(sample.encoding), times.log_time_ns)
        except Exception as exc:
            self._bad(st, str(exc))
            return False
        st.frame, st.frame_ns, st.frame_arrival = frame, times.log_time_ns, now
        return True

    def _receive_safely(self, sensor: str, sample: Any, now: float, wall: float, replaced: int = 0) -> bool:
        """`_receive`, with anything a peer's sample makes it raise counted as a bad payload: no message
        from the network stops the worker."""
        try:
            return self._receive(sensor, sample, now, wall, replaced)
        except Exception as exc:
            from unloc_stream.live.wire import exception_text

            self._bad(self.states[sensor], f"{type(exc).__name__}: {exception_text(exc)}")
            return False

    def _bad(self, st: SensorState, why: str) -> None:
        st.bad_payloads += 1
        if st.bad_payloads <= 3:
            print(f"localize: bad payload on /{st.sensor} (#{st.bad_payloads}): {why.splitlines()[0]}",
                  file=sys.stderr)

    def _pacing_sensor(self, now: float) -> str | None:
        """The pacing sensor: --pace while it is selected and alive, else the fastest selected alive one."""
        alive = [s for s in self.selected if self.states[s].alive(now, self.opts.max_age_s)]
        if self.pace in alive:
            return self.pace
        if not alive:
            return None
        return max(alive, key=lambda s: (self.states[s].nominal_hz, -self.selected.index(s)))

    def _gather(self, pace: str, now: float) -> dict[str, Any]:
        """The newest fresh frame of every selected sensor (the pacing one included); a frame left out
        for its age counts once as dropped stale."""
        frames: dict[str, Any] = {}
        for s in self.selected:
            st = self.states[s]
            if st.frame is None or st.token is False:
                continue
            if s != pace and now - st.frame_arrival > st.max_age_s(self.opts.max_age_s):
                if st.stale_counted_ns != st.frame_ns:  # each frame counts once
                    st.dropped_stale += 1
                    st.stale_counted_ns = st.frame_ns
                continue
            frames[s] = st.frame
        return frames

    def _update_state(self, now: float) -> None:
        alive = [s for s in self.selected if self.states[s].alive(now, self.opts.max_age_s)]
        if not any(st.frames_in for st in self.states.values()):
            self.state, self.message = "waiting_for_data", "no sensor frame received yet"
        elif not alive:
            self.state = "idle_no_sensors"
            self.message = f"no selected sensor alive ({', '.join(self.selected)}): publishing nothing"
            others = [s for s, st in self.states.items()
                      if s not in self.selected and st.alive(now, self.opts.max_age_s)]
            if others:  # say why: a file of other sensors, or a selection that left them out
                self.message += f"; frames come from {', '.join(others)}, which it does not use"
        elif len(alive) < len(self.selected):
            gone = [s for s in self.selected if s not in alive]
            self.state, self.message = "degraded", f"using {', '.join(alive)}; gone: {', '.join(gone)}"
        else:
            self.state, self.message = "running", f"using {', '.join(alive)}"

    def _publish(self, publishers: dict[str, Any], frames: dict[str, Any], pace: str, est: Estimate,
                 arrival: float) -> None:
        from unloc_stream.mcap.foxglove_msgs import frame_transform, pose_in_frame

        pace_ns = self.states[pace].frame_ns
        frame_id = getattr(self.predictor, "frame_id", WORLD_FRAME)
        order = list(frames)  # selection order, as gathered (the selection may change meanwhile)
        latency_ms = (time.monotonic() - arrival) * 1e3
        pos = [float(v) for v in est.position]
        quat = [float(v) for v in est.orientation_xyzw]
        estimate = {
            "timestamp_ns": int(pace_ns), "frame_id": frame_id,
            "pose": {"position": dict(zip("xyz", pos, strict=True)),
                     "orientation": dict(zip("xyzw", quat, strict=True))},
            "combination": "+".join(self.known.short_name(s) for s in order),
            "sensors": [{"sensor": s, "timestamp_ns": int(self.states[s].frame_ns)} for s in order],
            "model_id": self.predictor.model_id, "latency_ms": round(latency_ms, 3),
        }
        pose_pb = pose_in_frame(int(pace_ns), frame_id, np.asarray(pos), np.asarray(quat))
        publishers["pose"].put(pose_pb.SerializeToString(), pace_ns)
        tf = frame_transform(int(pace_ns), frame_id, estimate_frame(self.opts.name), pos, quat)
        publishers["tf"].put(tf.SerializeToString(), pace_ns)
        if "fix" in publishers:
            fix = estimate_fix(self.predictor.geo, int(pace_ns), self.opts.name, pos)
            publishers["fix"].put(fix.SerializeToString(), pace_ns)
        publishers["estimate"].put(json.dumps(estimate).encode(), pace_ns)
        if "ros2" in publishers:
            publishers["ros2"].put_pose(int(pace_ns), frame_id, pos, quat)
        with self._lock:
            self.estimates += 1
            self.latencies.append(latency_ms)
            for s in order:
                st = self.states[s]
                if st.used_counted_ns != st.frame_ns:  # a frame used by several estimates counts once
                    st.frames_used += 1
                    st.used_counted_ns = st.frame_ns

    def _publish_status(self, publishers: dict[str, Any]) -> None:
        """The status on its topic, stamped on the frames' clock (the newest frame's time plus the time
        since it arrived), so that a recording of a replayed drive keeps one timeline; before the first
        frame there is no such clock, and only the queryable answers."""
        status = self.status()
        with self._lock:
            clock = self._clock
        if clock is None:
            return
        log_time_ns = min(clock[0] + int((time.monotonic() - clock[1]) * 1e9), 2**63 - 1)
        publishers["status"].put(json.dumps(status).encode(), log_time_ns)

    def run(self, stop: threading.Event, on_ready: Callable[[], None] | None = None) -> dict[str, Any]:
        """Serve until `stop` is set (`on_ready` is called once the worker is reachable); the final status.
        UnlocError when a worker of the same name runs under the prefix (at the start, or seen later
        and started earlier)."""
        watch = self._refuse_a_second_of_the_name()
        try:
            self._serve(stop, on_ready)
        finally:
            with contextlib.suppress(Exception):
                watch.undeclare()
        if self.duplicate is not None:
            raise NetworkError(self.duplicate)
        return self.status()

    def _refuse_a_second_of_the_name(self) -> Any:
        """UnlocError when a worker of this name already runs under the prefix (its liveliness token is
        there); the subscriber that keeps watching for one that started earlier and is seen only later
        (two started at once, or a link that came up late): this worker then stops (`duplicate`)."""
        import zenoh

        name = self.opts.name
        key = worker_token_key(self.prefix, name)
        self._instance = (time.time_ns(), str(self.session.zid()))
        mine = instance_token_key(self.prefix, name, *self._instance)

        def on_instance(sample: Any) -> None:
            other = str(sample.key_expr)
            if sample.kind != zenoh.SampleKind.PUT or other == mine:
                return
            started, _, zid = other.rpartition("/")[2].partition("-")
            if not started.isdigit() or (int(started), zid) >= self._instance or self.duplicate is not None:
                return
            why = f"worker {name!r} also runs under {self.prefix}/ (session {zid[:32]}, started earlier)"
            if time.monotonic() - self.started <= DUPLICATE_RACE_S:
                self.duplicate = f"{why}: this one stops; give it another --name"
            elif not self.duplicate_seen:  # long after the start: a link that came up late; say so, go on
                self.duplicate_seen = why
                print(f"localize: {why}; both answer {key} (give one another --name)", file=sys.stderr)

        watch = self.session.liveliness().declare_subscriber(
            f"{key}/instance/*", zenoh.handlers.Callback(on_instance), history=True)
        # A session that has just connected may not have the others' tokens yet: ask again briefly.
        for attempt in range(DUPLICATE_CHECK_TRIES):
            replies = self.session.liveliness().get(key, timeout=DUPLICATE_CHECK_S)
            held = any(r.ok is not None for r in replies)
            if held or attempt == DUPLICATE_CHECK_TRIES - 1:
                break
            time.sleep(DUPLICATE_RETRY_S)
        if held:
            watch.undeclare()
            raise NetworkError(f"worker {name!r} already runs under {self.prefix}/ (its liveliness "
                               f"token {key} "
                             f"is held): not started; stop that one or give this one another --name")
        return _Both(watch, self.session.liveliness().declare_token(mine))

    def _serve(self, stop: threading.Event, on_ready: Callable[[], None] | None) -> None:
        import zenoh

        from unloc_stream.live.wire import SchemaServer, TopicPublisher

        subs: dict[str, Any] = {}
        decls: list[Any] = []
        with SchemaServer(self.session, self.prefix) as schemas:
            name = self.opts.name
            publishers = {
                role: TopicPublisher(self.session, self.prefix, _schema_info(topic, schema), schemas)
                for role, topic, schema in (("pose", estimate_pose_topic(name), "foxglove.PoseInFrame"),
                                            ("estimate", estimate_topic(name), "unloc.PoseEstimate"),
                                            ("tf", TF, "foxglove.FrameTransform"),
                                            ("status", worker_status_topic(name), "unloc.WorkerStatus"))
            }
            if getattr(self.predictor, "geo", None) is not None:
                publishers["fix"] = TopicPublisher(
                    self.session, self.prefix, _schema_info(estimate_fix_topic(name), "foxglove.LocationFix"),
                    schemas)
            if self.opts.ros2_domain is not None:
                from unloc_stream.live.ros2_live import Ros2PosePublisher

                publishers["ros2"] = Ros2PosePublisher(self.session, self.opts.ros2_domain, name,
                                                       self.opts.ros2_topic)
            try:
                for s in self.states:
                    subs[s] = self.session.declare_subscriber(
                        topic_to_key(self.topics[s], self.prefix), zenoh.handlers.RingChannel(1))
                # The receivers run before the token tells publishers that the worker is there.
                inbox = _Inbox()
                for s, sub in subs.items():
                    threading.Thread(target=inbox.pump, args=(s, sub), name=f"recv:{s}", daemon=True).start()
                decls.append(self.session.liveliness().declare_subscriber(
                    f"{self.prefix}/*", zenoh.handlers.Callback(self._on_liveliness), history=True))
                decls.append(self.session.declare_queryable(
                    sensors_key(self.prefix, name), zenoh.handlers.Callback(self._on_sensors_query)))
                decls.append(self.session.declare_queryable(
                    status_key(self.prefix, name), zenoh.handlers.Callback(self._on_status_query)))
                decls.append(self.session.liveliness().declare_token(worker_token_key(self.prefix, name)))
                if on_ready is not None:
                    on_ready()
                self._loop(stop, inbox, publishers)
            finally:
                self.state, self.message = "stopping", "stopping"
                for d in decls:
                    d.undeclare()
                for sub in subs.values():
                    sub.undeclare()
                for pub in publishers.values():
                    pub.close()

    def _loop(self, stop: threading.Event, inbox: _Inbox, publishers: dict[str, Any]) -> None:
        next_status = time.monotonic()
        while not stop.is_set() and self.duplicate is None:
            arrived = inbox.take(timeout_s=0.05)
            now = time.monotonic()
            paced: str | None = None
            arrival = now
            with self._lock:
                fresh = {s for s, (sample, at, wall, replaced) in arrived.items()
                         if self._receive_safely(s, sample, at, wall, replaced)}
                # The pace is decided after the whole batch is accounted for (who is alive now).
                pace = self._pacing_sensor(now)
                if pace in fresh:
                    paced, arrival = pace, arrived[pace][1]
                self._update_state(now)
                frames = self._gather(paced, now) if paced is not None else {}
            if paced is not None and frames:
                try:
                    est = self.predictor.predict(frames, paced)
                    if not (np.isfinite(est.position).all() and np.isfinite(est.orientation_xyzw).all()):
                        raise ValueError("the pose is not finite (NaN or infinite values in a frame?)")
                except Exception as exc:
                    self.predictions_skipped += 1
                    self.predictions_failed += 1
                    if self.predictions_failed <= 3:
                        text = (str(exc) or type(exc).__name__).splitlines()[0]
                        print(f"localize: prediction failed: {text}", file=sys.stderr)
                else:
                    self._publish(publishers, frames, paced, est, arrival)
            with self._lock:
                if paced:
                    self.predictions_skipped += self.states[paced].skipped
                    self.states[paced].skipped = 0
            if now >= next_status:
                self._publish_status(publishers)
                next_status = now + self.opts.status_period_s


SETTLE_S = 0.001
"""How long the loop waits, after a first frame, for the frames arriving with it before it handles them.

Frames stamped at one instant (the three mono cameras, the two Velodynes) arrive one after the other.
Handling the first one (its accounting, and for a selected sensor its decoding, which holds the GIL for
up to milliseconds: a LiDAR scan 1.7 ms, a radar scan 9 ms) took the GIL that the receiver threads of the
others needed to stamp their frames; sleeping leaves it to them, and the loop then handles
the group in one pass."""


class _Both:
    """Undeclares two declarations as one."""

    def __init__(self, *decls: Any) -> None:
        self._decls = decls

    def undeclare(self) -> None:
        for d in self._decls:
            d.undeclare()


class _Inbox:
    """The newest sample of each sensor: one receiver thread per RingChannel(1) fills it, the loop empties it.

    The threads wake the loop at once (no polling); a sample the loop has not taken yet is replaced by a
    newer one, so the worker never works on a queue of stale frames.
    """

    def __init__(self, settle_s: float = SETTLE_S) -> None:
        self.settle_s = settle_s
        self._cond = threading.Condition()
        self._slots: dict[str, tuple[Any, float, float, int]] = {}

    def pump(self, sensor: str, sub: Any) -> None:
        """Receive until the subscriber is undeclared (recv then raises)."""
        while True:
            try:
                sample = sub.handler.recv()
            except Exception:
                return
            with self._cond:
                pending = self._slots.get(sensor)
                replaced = 0 if pending is None else pending[3] + 1
                self._slots[sensor] = (sample, time.monotonic(), time.time(), replaced)
                self._cond.notify()

    def take(self, timeout_s: float) -> dict[str, tuple[Any, float, float, int]]:
        """What arrived since the last call: sample, monotonic and wall arrival time, and how many samples
        of the sensor it replaced. Waits up to `timeout_s` for a first sample, then `settle_s` more for
        the frames arriving with it."""
        with self._cond:
            if not self._slots:
                self._cond.wait(timeout_s)
            if not self._slots:
                return {}
        if self.settle_s > 0:
            time.sleep(self.settle_s)  # the receivers stamp what arrives meanwhile; nothing wakes the loop
        with self._cond:
            out, self._slots = self._slots, {}
        return out


def _schema_info(topic: str, schema_name: str) -> Any:
    """The announced schema of a topic the worker publishes."""
    from unloc_stream.live.wire import local_schema

    return local_schema(topic, schema_name)
