"""A settings dataclass as a JSON file: how a parent process hands a child its settings object."""

from __future__ import annotations

import json
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any, ClassVar, TypeVar

from unloc_stream.errors import ConfigError

T = TypeVar("T")


def settings_json(settings: Any) -> str:
    """The settings as one JSON object (`asdict`, paths as text)."""
    return json.dumps({k: str(v) if isinstance(v, Path) else v for k, v in asdict(settings).items()})


def read_settings(cls: type[T], path: Path, what: str) -> T:
    """The `cls` a `settings_json` file holds (its own checks run); ConfigError naming the file for
    anything else."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: not {what} ({exc})") from None
    names = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    if not isinstance(data, dict) or set(data) - names:
        raise ConfigError(f"{path}: not {what} (a JSON object of {', '.join(sorted(names))})")
    try:
        return cls(**data)
    except TypeError as exc:
        raise ConfigError(f"{path}: not {what} ({exc})") from None


class JsonSettings:
    """For a frozen settings dataclass: `to_json()` and `from_json(path)`, as a parent hands a child
    process its settings (`unloc pipeline` to its replay, worker and recorder)."""

    kind: ClassVar[str] = "settings"
    """What a file of them is called in an error."""

    def to_json(self) -> str:
        """The settings as one JSON object."""
        return settings_json(self)

    @classmethod
    def from_json(cls: type[T], path: Path) -> T:
        """The settings a `to_json` file holds; ConfigError naming the file for anything else."""
        return read_settings(cls, path, cls.kind)  # type: ignore[attr-defined]
