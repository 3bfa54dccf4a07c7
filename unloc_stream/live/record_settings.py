"""The settings of a recording (`unloc record`, and the recorder `unloc pipeline` starts), checked once."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from unloc_stream.errors import ConfigError
from unloc_stream.settings_file import JsonSettings


@dataclass(frozen=True)
class RecordSettings(JsonSettings):
    """Where a recorder writes, what it keeps and how it compresses; invalid values raise ConfigError
    naming the option."""

    kind = "record settings"

    out: Path
    topics: tuple[str, ...] | None = None
    """Topics to keep (None: everything under the prefix)."""
    duration: float | None = None
    """Stop after this many seconds (None: when interrupted)."""
    force: bool = False
    compression: str = "zstd"
    zstd_level: int | None = None
    """zstd's level (None: the recorder's 1, which keeps up with the sensors)."""
    idle_priority: bool = False
    max_queue_mb: float | None = None
    """Received bytes that may wait to be written before samples are dropped (None: 1024)."""
    name: str = "recorder"

    def __post_init__(self) -> None:
        from unloc_stream.mcap.writer import check_zstd_option

        object.__setattr__(self, "out", Path(self.out))
        if self.topics is not None:
            object.__setattr__(self, "topics", tuple(str(t) for t in self.topics))
        if self.compression not in ("zstd", "lz4", "none"):
            raise ConfigError(f"--compression {self.compression}: use zstd, lz4 or none")
        check_zstd_option(self.compression, self.zstd_level)
        if self.duration is not None and not self.duration > 0:
            raise ConfigError(f"--duration {self.duration}: must be > 0 seconds")
        if self.max_queue_mb is not None and not self.max_queue_mb > 0:
            raise ConfigError(f"--max-queue-mb {self.max_queue_mb}: must be > 0")
