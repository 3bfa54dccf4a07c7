"""The registry of dataset converters: every module of this package that defines `DATASET` is one.

Adding a dataset is one new file `unloc_stream/datasets/<name>.py` with a `Dataset` subclass assigned to
`DATASET`; `unloc convert <name>` finds it here.
"""

from __future__ import annotations

import importlib
import pkgutil
from functools import cache

from unloc_stream.datasets.base import Dataset
from unloc_stream.errors import ConfigError

# Modules of the package that are shared parts, not datasets.
_NOT_DATASETS = {
    "base", "convert", "decoding", "groundtruth", "heap", "navtech", "pipeline", "png_gray", "pose_tables",
    "spool", "velodyne",
}


@cache
def registry() -> dict[str, type[Dataset]]:
    """Dataset name -> class, for every module of the package that defines DATASET."""
    out: dict[str, type[Dataset]] = {}
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name in _NOT_DATASETS or info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        cls = getattr(module, "DATASET", None)
        if cls is not None:
            out[cls.name] = cls
    return out


def get_dataset(name: str) -> type[Dataset]:
    """The converter class of a dataset name; UnlocError listing the known ones."""
    known = registry()
    if name not in known:
        raise ConfigError(f"unknown dataset {name!r} (known: {', '.join(sorted(known))})")
    return known[name]
