"""A sensor rig as data: each sensor's name, modality, topic, nominal rate, frame and extrinsics.

A converted drive's rig is built from what its dataset listed (`Rig.from_listing`) and recorded in the
file's `unloc/convert.json`; the project's default rig comes from the topic table (`schemas/topics.json`),
and gives the live worker the nominal rate of every sensor it may see. The model core knows modalities
only; which sensor has which modality is the rig's fact.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import cache
from typing import TYPE_CHECKING, Any

from unloc_core.sensors import SENSOR_MODALITY

if TYPE_CHECKING:
    from unloc_stream.datasets.base import Listing


@dataclass(frozen=True)
class SensorSpec:
    """One sensor of a rig."""

    name: str
    modality: str
    """lidar, camera or radar: the network stream its frames go through."""
    topic: str
    rate_hz: float
    """Nominal frames per second (a converted drive's: its median frame period)."""
    frame_id: str
    extrinsics: tuple[float, ...] | None = None
    """The sensor's pose in base_link (REP-103: x forward, y left, z up): x y z (m), qx qy qz qw; None where
    the source gives none."""


@dataclass(frozen=True)
class Rig:
    """The sensors of a vehicle, by name."""

    sensors: tuple[SensorSpec, ...]

    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.sensors)

    def rates(self) -> dict[str, float]:
        """Sensor name -> nominal rate (Hz)."""
        return {s.name: s.rate_hz for s in self.sensors}

    def to_dict(self) -> dict[str, Any]:
        """The rig as plain values (what a file records)."""
        return {"sensors": [asdict(s) for s in self.sensors]}

    @classmethod
    def from_listing(cls, listing: Listing) -> Rig:
        """The rig of a dataset listing: every sensor with a modality among its frames, with its topic,
        frame, median frame rate and the static transform that places it in the vehicle frame."""
        import numpy as np

        times: dict[str, list[int]] = {}
        first: dict[str, tuple[str, str]] = {}
        for f in listing.frames:
            if f.sensor in SENSOR_MODALITY:
                times.setdefault(f.sensor, []).append(f.timestamp_ns)
                first.setdefault(f.sensor, (f.topic, f.frame_id))
        placed = {t.child: (*t.translation, *t.rotation_xyzw) for t in listing.transforms}
        out = []
        for sensor, stamps in times.items():
            steps = np.diff(np.sort(np.asarray(stamps, dtype=np.int64)))
            steps = steps[steps > 0]
            rate = round(1e9 / float(np.median(steps)), 3) if len(steps) else 0.0
            topic, frame = first[sensor]
            extrinsics = placed.get(frame)
            out.append(SensorSpec(sensor, str(SENSOR_MODALITY[sensor]), topic, rate, frame,
                                  tuple(float(v) for v in extrinsics) if extrinsics else None))
        return cls(tuple(out))


@cache
def default_rig() -> Rig:
    """Every sensor of the topic table (schemas/topics.json) that has a modality, at its nominal rate."""
    from unloc_stream.mcap.schemas import topic_table

    out = []
    for entry in topic_table().get("topics", []):
        name, rate = str(entry.get("topic", "")).lstrip("/"), entry.get("rate_hz")
        if name in SENSOR_MODALITY and isinstance(rate, int | float) and rate > 0:
            out.append(SensorSpec(name, str(SENSOR_MODALITY[name]), f"/{name}", float(rate), name))
    return Rig(tuple(out))
