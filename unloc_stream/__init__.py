"""unloc: driving logs to MCAP, UnLoc localization (live over Zenoh or in batch), poses back to MCAP.

The public API, each name imported on first use (so that converting or reading a file never loads torch):

    from unloc_stream import ConvertSettings, TrainSettings, convert, score, train

    convert("oxford", "drive_folder", "drive.mcap")
    train(TrainSettings(files=("drive.mcap",), output="model.pt", epochs=5))
    result = score("test.mcap", "model.pt", "scored.mcap")
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS: dict[str, tuple[str, str]] = {
    "convert": ("unloc_stream.datasets.convert", "convert"),
    "ConvertSettings": ("unloc_stream.datasets.convert", "ConvertSettings"),
    "train": ("unloc_stream.batch.training", "train"),
    "TrainSettings": ("unloc_stream.batch.training", "TrainSettings"),
    "score": ("unloc_stream.batch.scoring", "score_with_model"),
    "score_recorded": ("unloc_stream.batch.scoring", "score_recorded"),
    "evaluate": ("unloc_stream.batch.evaluation", "evaluate"),
    "ScoreSettings": ("unloc_stream.batch.evaluation", "ScoreSettings"),
    "ReplaySettings": ("unloc_stream.live.replay", "ReplaySettings"),
    "WorkerSettings": ("unloc_stream.live.worker_settings", "WorkerSettings"),
    "ScoreResult": ("unloc_stream.batch.scoring", "ScoreResult"),
    "run_pipeline": ("unloc_stream.live.pipeline", "run_pipeline"),
    "PipelineSpec": ("unloc_stream.live.pipeline", "PipelineSpec"),
    "Localizer": ("unloc_core.localizer", "Localizer"),
    "Checkpoint": ("unloc_core.checkpoint", "Checkpoint"),
    "load_checkpoint": ("unloc_stream.rig", "load_checkpoint"),
    "Rig": ("unloc_stream.rig", "Rig"),
    "rig_of_file": ("unloc_stream.rig", "rig_of_file"),
    "SensorSet": ("unloc_core.sensors", "SensorSet"),
    "McapReader": ("unloc_stream.mcap.reader", "McapReader"),
    "McapWriter": ("unloc_stream.mcap.writer", "McapWriter"),
    **{name: ("unloc_stream.errors", name) for name in
       ("UnlocError", "ConfigError", "InputError", "FormatError", "OutputError", "NetworkError")},
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    """Import a public name's module when the name is first used."""
    try:
        module, attr = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'unloc_stream' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
