"""Sensor names, their modality and the paper's short names (L1, L2, C1, C2, C3, R)."""

from __future__ import annotations

from enum import StrEnum


class Modality(StrEnum):
    """The three input modalities; each picks one stream of the network."""

    LIDAR = "lidar"
    CAMERA = "camera"
    RADAR = "radar"


SENSOR_MODALITY: dict[str, Modality] = {
    "velodyne_left": Modality.LIDAR,
    "velodyne_right": Modality.LIDAR,
    "lidar": Modality.LIDAR,
    "mono_left": Modality.CAMERA,
    "mono_right": Modality.CAMERA,
    "mono_rear": Modality.CAMERA,
    "stereo_left": Modality.CAMERA,
    "stereo_centre": Modality.CAMERA,
    "stereo_right": Modality.CAMERA,
    "radar": Modality.RADAR,
}

SHORT_NAMES: dict[str, str] = {
    "L1": "velodyne_left",
    "L2": "velodyne_right",
    "C1": "mono_left",
    "C2": "mono_right",
    "C3": "mono_rear",
    "R": "radar",
}

PAPER_SENSORS: tuple[str, ...] = tuple(SHORT_NAMES.values())


def resolve_sensor(name: str) -> str:
    """Map a sensor name or paper short name (L1, C1, R, ...) to the sensor name; ValueError if unknown."""
    key = name.strip()
    if key in SENSOR_MODALITY:
        return key
    if key.upper() in SHORT_NAMES:
        return SHORT_NAMES[key.upper()]
    known = ", ".join([*SENSOR_MODALITY, *SHORT_NAMES])
    raise ValueError(f"unknown sensor {name!r} (known: {known})")


def resolve_sensors(names: str | list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """Resolve a comma-separated string or a list of names, keeping order and dropping repeats."""
    items = names.split(",") if isinstance(names, str) else list(names)
    out: list[str] = []
    for item in items:
        if not item.strip():
            continue
        sensor = resolve_sensor(item)
        if sensor not in out:
            out.append(sensor)
    if not out:
        raise ValueError("empty sensor set")
    return tuple(out)


def short_name(sensor: str) -> str:
    """The paper's short name of a sensor, or the sensor name itself when it has none."""
    for short, full in SHORT_NAMES.items():
        if full == sensor:
            return short
    return sensor


def modality_of(sensor: str) -> Modality:
    """The modality of a sensor name; ValueError if the name is unknown."""
    return SENSOR_MODALITY[resolve_sensor(sensor)]
