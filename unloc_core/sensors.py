"""The modalities and the sensor set a model is built for: sensor name -> modality, with short aliases.

The model core knows modalities only. Which sensors a rig has, and what each one is, is data: a converted
drive's rig gives it, a checkpoint stores it, and the model takes it.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import Any


class Modality(StrEnum):
    """The three input modalities; each picks one stream of the network."""

    LIDAR = "lidar"
    CAMERA = "camera"
    RADAR = "radar"


# A sensor name is a topic segment and a part of a combination name (L1+C1+R), so it keeps to these.
_NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.")
MAX_SENSORS = 64


def _check_name(name: object, what: str) -> str:
    if not isinstance(name, str) or not name or len(name) > 64 or not set(name) <= _NAME_CHARS:
        raise ValueError(f"{what} {name!r} is not a sensor name (1-64 letters, digits, '_', '-', '.')")
    return name


@dataclass(frozen=True)
class SensorSet:
    """Sensors in order with their modality, and aliases (short names such as the paper's L1) for them."""

    modalities: tuple[tuple[str, Modality], ...]
    aliases: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        if len(self.modalities) > MAX_SENSORS:
            raise ValueError(f"{len(self.modalities)} sensors: at most {MAX_SENSORS}")
        names = [_check_name(n, "sensor") for n, _ in self.modalities]
        if len(set(names)) != len(names):
            raise ValueError(f"sensor set names a sensor twice: {', '.join(names)}")
        for alias, target in self.aliases:
            _check_name(alias, "alias")
            if target not in names:
                raise ValueError(f"alias {alias} names {target!r}, not a sensor of the set")
            if alias in names and alias != target:
                raise ValueError(f"alias {alias} is also the name of another sensor")

    @classmethod
    def of(cls, modalities: Mapping[str, str | Modality], aliases: Mapping[str, str] | None = None
           ) -> SensorSet:
        """From {name: modality} and {alias: name}; ValueError for an unknown modality or a bad name."""
        items = []
        for name, modality in modalities.items():
            try:
                items.append((name, Modality(modality)))
            except ValueError:
                raise ValueError(f"sensor {name!r}: unknown modality {modality!r} "
                                 f"(known: {', '.join(Modality)})") from None
        return cls(tuple(items), tuple((a, n) for a, n in (aliases or {}).items()))

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(n for n, _ in self.modalities)

    def __iter__(self) -> Iterator[str]:
        return iter(self.names)

    def __len__(self) -> int:
        return len(self.modalities)

    def __contains__(self, name: object) -> bool:
        return any(n == name for n, _ in self.modalities)

    def modality_of(self, sensor: str) -> Modality:
        """The modality of a sensor (or alias); ValueError naming the known sensors if it is not one."""
        name = self.resolve(sensor)
        return next(m for n, m in self.modalities if n == name)

    def with_modality(self, modality: Modality) -> tuple[str, ...]:
        """The sensors of one modality, in order."""
        return tuple(n for n, m in self.modalities if m is modality)

    def resolve(self, name: str) -> str:
        """A sensor name or alias (aliases in any case: l1 = L1) → the sensor name; ValueError if unknown."""
        key = str(name).strip()
        if key in self:
            return key
        for alias, target in self.aliases:
            if alias.upper() == key.upper():
                return target
        known = ", ".join([*self.names, *(a for a, _ in self.aliases)]) or "none"
        raise ValueError(f"unknown sensor {name!r} (known: {known})")

    def resolve_many(self, names: str | Iterable[str]) -> tuple[str, ...]:
        """Resolve a comma-separated string or a list of names, keeping order and dropping repeats."""
        items = names.split(",") if isinstance(names, str) else list(names)
        out: list[str] = []
        for item in items:
            if not item.strip():
                continue
            sensor = self.resolve(item)
            if sensor not in out:
                out.append(sensor)
        if not out:
            raise ValueError("empty sensor set")
        return tuple(out)

    def short_name(self, sensor: str) -> str:
        """The sensor's alias (the paper's L1, C1, R, ...), or its name where it has none."""
        return next((a for a, n in self.aliases if n == sensor), sensor)

    def labels(self) -> dict[str, str]:
        """{sensor: its short name (or its name)} for every sensor, for reports."""
        return {n: self.short_name(n) for n in self.names}

    def subset(self, names: str | Iterable[str]) -> SensorSet:
        """The named sensors (names or aliases) in the given order, with their aliases."""
        keep = self.resolve_many(names if isinstance(names, str) else list(names))
        mods = dict(self.modalities)
        aliases = tuple((a, n) for a, n in self.aliases if n in keep)
        return SensorSet(tuple((n, mods[n]) for n in keep), aliases)

    def merged(self, other: SensorSet, where: str = "") -> SensorSet:
        """This set, then the sensors of `other` it lacks; ValueError where a name's modality differs."""
        mods = dict(self.modalities)
        for name, modality in other.modalities:
            if mods.setdefault(name, modality) is not modality:
                raise ValueError(f"{where or 'sensor sets'}: {name} is {mods[name]} in one and {modality} in "
                                 "another")
        aliases = dict(self.aliases)
        for alias, target in other.aliases:
            aliases.setdefault(alias, target)
        return SensorSet(tuple(mods.items()), tuple(aliases.items()))

    def to_dict(self) -> dict[str, Any]:
        """Plain values: {'modalities': {name: modality}, 'aliases': {alias: name}} (order kept)."""
        return {"modalities": {n: str(m) for n, m in self.modalities}, "aliases": dict(self.aliases)}

    @classmethod
    def from_dict(cls, data: Any) -> SensorSet:
        """Inverse of to_dict; ValueError for anything else."""
        if not isinstance(data, Mapping) or not isinstance(data.get("modalities"), Mapping):
            raise ValueError("sensor set is not a map with 'modalities'")
        aliases = data.get("aliases") or {}
        if not isinstance(aliases, Mapping):
            raise ValueError("sensor set 'aliases' is not a map")
        return cls.of(dict(data["modalities"]), {str(a): str(n) for a, n in aliases.items()})
