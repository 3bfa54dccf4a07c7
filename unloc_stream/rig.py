"""A sensor rig as data: each sensor's name, modality, topic, nominal rate, frame and extrinsics.

A converted drive's rig is built from what its dataset listed (`Rig.from_listing`) and recorded in the
file's `unloc/convert.json`; `rig_of_file` reads it back. The project's default rig comes from the topic
table (`schemas/topics.json`: its `sensors` list gives each sensor's modality and paper short name, its
topics the nominal rates), and serves files without a recorded rig. The model core knows modalities
only; which sensor has which modality is the rig's fact, handed to the model as a `SensorSet`.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

from unloc_core.sensors import Modality, SensorSet
from unloc_stream.errors import FormatError

if TYPE_CHECKING:
    from unloc_core.checkpoint import Checkpoint
    from unloc_stream.datasets.base import Listing

CONVERT_FACTS = "unloc/convert.json"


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
        """Sensor name -> nominal rate (Hz); sensors without a known rate are left out."""
        return {s.name: s.rate_hz for s in self.sensors if s.rate_hz > 0}

    def topics(self) -> dict[str, str]:
        """Sensor name -> the topic of its frames."""
        return {s.name: s.topic for s in self.sensors}

    def sensor_set(self) -> SensorSet:
        """The rig's sensors and modalities for the model, with the default rig's aliases (L1 .. R)."""
        aliases = dict(default_sensors().aliases)
        return SensorSet.of({s.name: s.modality for s in self.sensors},
                            {a: n for a, n in aliases.items() if n in self.names()})

    def only(self, names: Iterable[str]) -> Rig:
        """The named sensors of the rig, in the given order (names it lacks are left out)."""
        by_name = {s.name: s for s in self.sensors}
        return Rig(tuple(by_name[n] for n in names if n in by_name))

    def to_dict(self) -> dict[str, Any]:
        """The rig as plain values (what a file records)."""
        return {"sensors": [asdict(s) for s in self.sensors]}

    @classmethod
    def from_dict(cls, data: Any, where: str = "rig") -> Rig:
        """Inverse of to_dict; FormatError naming `where` and the field for anything else."""
        rows = data.get("sensors") if isinstance(data, dict) else None
        if not isinstance(rows, list):
            raise FormatError(f"{where}: the rig is not a map with a 'sensors' list")
        out = []
        for i, row in enumerate(rows):
            at = f"{where}: rig sensor {i}"
            if not isinstance(row, dict):
                raise FormatError(f"{at} is not a map")
            name, modality, topic, frame = (row.get(k) for k in ("name", "modality", "topic", "frame_id"))
            if not all(isinstance(v, str) and v for v in (name, topic, frame)):
                raise FormatError(f"{at}: name, topic and frame_id must be non-empty text")
            if modality not in tuple(Modality):
                raise FormatError(f"{at} ({name}): modality {modality!r} is not one of {', '.join(Modality)}")
            rate = row.get("rate_hz")
            if isinstance(rate, bool) or not isinstance(rate, int | float) or not 0 <= rate < 1e6:
                raise FormatError(f"{at} ({name}): rate_hz {rate!r} is not a rate in Hz")
            extrinsics = row.get("extrinsics")
            if extrinsics is not None and (not isinstance(extrinsics, list | tuple) or len(extrinsics) != 7
                                           or not all(isinstance(v, int | float) for v in extrinsics)):
                raise FormatError(f"{at} ({name}): extrinsics must be 7 numbers (x y z qx qy qz qw)")
            out.append(SensorSpec(name, modality, topic, float(rate), frame,
                                  tuple(float(v) for v in extrinsics) if extrinsics is not None else None))
        rig = cls(tuple(out))
        try:
            rig.sensor_set()
        except ValueError as exc:
            raise FormatError(f"{where}: {exc}") from None
        return rig

    @classmethod
    def from_listing(cls, listing: Listing) -> Rig:
        """The rig of a dataset listing: every sensor with a modality among its frames, with its topic,
        frame, median frame rate and the static transform that places it in the vehicle frame."""
        import numpy as np

        known = default_sensors()
        times: dict[str, list[int]] = {}
        first: dict[str, tuple[str, str]] = {}
        for f in listing.frames:
            if f.sensor in known:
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
            out.append(SensorSpec(sensor, str(known.modality_of(sensor)), topic, rate, frame,
                                  tuple(float(v) for v in extrinsics) if extrinsics else None))
        return cls(tuple(out))


@cache
def _default_table() -> tuple[tuple[dict[str, Any], ...], dict[str, float]]:
    from unloc_stream.mcap.schemas import schema_dir, topic_table

    table = topic_table()
    rows = (table.get("sensors") or {}).get("list")
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise FormatError(f"{schema_dir() / 'topics.json'}: 'sensors' has no 'list' of sensor maps")
    rates = {str(e.get("topic", "")): e.get("rate_hz") for e in table.get("topics", [])}
    return tuple(rows), {t: float(r) for t, r in rates.items() if isinstance(r, int | float) and r > 0}


@cache
def default_sensors() -> SensorSet:
    """The default rig's sensor set: every sensor of the topic table with its modality and alias."""
    rows, _ = _default_table()
    try:
        return SensorSet.of({str(r.get("name")): str(r.get("modality")) for r in rows},
                            {str(r["alias"]): str(r.get("name")) for r in rows if r.get("alias")})
    except ValueError as exc:
        raise FormatError(f"schemas/topics.json: sensors: {exc}") from None


def paper_sensors() -> tuple[str, ...]:
    """The paper's six sensors (L1, L2, C1, C2, C3, R) in the paper's order."""
    return tuple(name for _, name in default_sensors().aliases)


@cache
def default_rig() -> Rig:
    """Every sensor of the topic table that has a nominal rate, on the topic of its name."""
    _, rates = _default_table()
    sensors = default_sensors()
    return Rig(tuple(SensorSpec(n, str(sensors.modality_of(n)), f"/{n}", rates[f"/{n}"], n)
                     for n in sensors if f"/{n}" in rates))


def known_sensors(model: SensorSet | None = None) -> SensorSet:
    """The names a combination may use: the model's sensors and the default rig's (with the paper's
    short names); the model's alone where the two give one name different modalities."""
    if model is None:
        return default_sensors()
    try:
        return model.merged(default_sensors())
    except ValueError:
        return model


def resolve_names(names: str | Iterable[str], model: SensorSet | None = None) -> tuple[str, ...]:
    """Sensor names or short names (L1, ...) as sensor names, in order, without repeats: against the
    model's sensors and the default rig's; without a model a name the default rig lacks stays as it is
    (the model it is used with checks it). ValueError for an unknown or malformed name."""
    if model is not None:
        return known_sensors(model).resolve_many(names)
    items = [n.strip() for n in (names.split(",") if isinstance(names, str) else names) if n.strip()]
    default = default_sensors()
    out: list[str] = []
    for item in items:
        try:
            name = default.resolve(item)
        except ValueError:
            name = SensorSet.of({item: Modality.LIDAR}).names[0]  # checks the name's characters
        if name not in out:
            out.append(name)
    if not out:
        raise ValueError("empty sensor set")
    return tuple(out)


def rig_of_file(path: str | Path) -> Rig:
    """The rig recorded in a converted file's unloc/convert.json; the default rig for a file without
    one (recorded by other tools, or converted before rigs were recorded); FormatError for a bad one."""
    from unloc_stream.mcap.reader import McapReader

    with McapReader(path) as reader:
        if not any(a.name == CONVERT_FACTS for a in reader.attachments()):
            return default_rig()
        raw = reader.attachment(CONVERT_FACTS)
    where = f"{path}: {CONVERT_FACTS}"
    try:
        facts = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FormatError(f"{where}: not JSON ({exc})") from None
    if not isinstance(facts, dict) or "rig" not in facts:
        return default_rig()
    return Rig.from_dict(facts["rig"], where)


def rig_of_files(paths: Iterable[Path]) -> Rig:
    """The rig of several files (each sensor as the first file that has it gives it); FormatError where
    two files give one sensor two modalities."""
    specs: dict[str, SensorSpec] = {}
    for path in paths:
        for spec in rig_of_file(path).sensors:
            first = specs.setdefault(spec.name, spec)
            if first.modality != spec.modality:
                raise FormatError(f"{path}: {spec.name} is {spec.modality}, another file's rig makes it "
                                  f"{first.modality}")
    return Rig(tuple(specs.values())) if specs else default_rig()


def load_checkpoint(path: str | Path) -> Checkpoint:
    """A checkpoint file; those of format versions 1 and 2 (sensor names only) get the default rig's
    modalities, which they were trained with."""
    from unloc_core.checkpoint import load_checkpoint as load

    return load(path, default_sensors())
