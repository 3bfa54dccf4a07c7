"""The settings of a live worker (`unloc localize`, and the worker `unloc pipeline` starts), checked once."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from unloc_core.sensors import SensorSet
from unloc_stream.errors import ConfigError
from unloc_stream.live.ros2_live import DEFAULT_POSE_TOPIC, check_topic_name, resolve_domain
from unloc_stream.settings_file import JsonSettings


def check_name(name: str) -> str:
    """A worker name is one key chunk: no '/', no wildcards."""
    if not name or any(ch in name for ch in "/*$?#"):
        raise ConfigError(f"--name {name!r}: must be one key chunk without / * $ ? #")
    return name


@dataclass(frozen=True)
class WorkerSettings(JsonSettings):
    """Which model a worker runs, with which sensors, under which name; invalid values raise ConfigError
    naming the option."""

    kind = "worker settings"

    model: Path
    sensors: str | None = None
    """Sensors to use: names or short names, comma-separated (None: the model's)."""
    name: str = "worker"
    pace: str | None = None
    """The pacing sensor (None: the fastest selected one alive)."""
    max_age: float | None = None
    """Max age in seconds of a sensor's newest frame (None: 5 periods at its rate, within 0.3-0.8 s)."""
    device: str = "auto"
    threads: int = field(default_factory=lambda: max(1, (os.cpu_count() or 2) // 2))
    """Torch CPU threads (few threads keep the latency of one prediction low)."""
    fusion: str = "auto"
    refine: str = "auto"
    ros2: bool = False
    """Also publish the estimates for ROS 2 nodes (PoseWithCovarianceStamped on rmw_zenoh's keys)."""
    domain: int | None = None
    """The ROS domain of `ros2` (None: $ROS_DOMAIN_ID, else 0), resolved when the settings are made."""
    ros2_topic: str = DEFAULT_POSE_TOPIC
    """The ROS 2 topic of the estimates."""
    rig: Path | None = None
    """A converted drive whose recorded rig (unloc/convert.json) gives the sensors' topics and nominal
    rates (None: the rig the model was trained on, else the default rig)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "model", Path(self.model))
        if self.rig is not None:
            object.__setattr__(self, "rig", Path(self.rig))
        check_name(self.name)
        self.chosen()
        if self.max_age is not None and not self.max_age > 0:
            raise ConfigError(f"--max-age {self.max_age}: must be > 0")
        if self.threads < 1:
            raise ConfigError(f"--threads {self.threads}: must be >= 1")
        object.__setattr__(self, "domain", resolve_domain(self.ros2, self.domain))
        check_topic_name("--ros2-topic", self.ros2_topic)

    @property
    def ros2_domain(self) -> int | None:
        """The ROS domain the estimates also go to; None: no ROS 2 topic."""
        return self.domain if self.ros2 else None

    def chosen(self, model: SensorSet | None = None) -> tuple[tuple[str, ...] | None, str | None]:
        """The sensors (None: the model's) and the pacing sensor, by their full names (resolved against
        the model's sensor set where given)."""
        from unloc_stream.rig import resolve_names

        try:
            sensors = resolve_names(self.sensors, model) if self.sensors else None
            pace = resolve_names(self.pace, model)[0] if self.pace else None
        except ValueError as exc:
            raise ConfigError(f"--sensors/--pace: {exc}") from None
        if pace and sensors and pace not in sensors:
            raise ConfigError(f"--pace {self.pace}: not among --sensors {self.sensors}")
        return (tuple(sensors) if sensors else None), pace

    def check_trained_for(self, model: SensorSet | tuple[str, ...]) -> None:
        """ConfigError when the sensors or the pacing sensor are ones the checkpoint was not trained for."""
        sensors, pace = self.chosen(model if isinstance(model, SensorSet) else None)
        known = tuple(model)
        unknown = [s for s in (sensors or ()) if s not in known]
        if unknown:
            raise ConfigError(f"--sensors: {self.model} was not trained for {', '.join(unknown)} "
                              f"(it knows {', '.join(known)})")
        if pace and pace not in known:
            raise ConfigError(f"--pace {self.pace}: {self.model} was not trained for it "
                              f"(it knows {', '.join(known)})")
