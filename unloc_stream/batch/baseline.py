"""The place-recognition baseline on the samples a model is scored on: the reference beside every figure.

Each scored sample is placed at the pose of its most similar sample in the database files, by the
classical descriptors of `unloc_core.place_recognition` (Scan Context, radar polar, image thumbnail);
a combination of sensors sums their standardised similarities. Descriptors are computed in the decoder
processes, as the model's inputs are.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from unloc_core.place_recognition import DescriptorSettings, describe, retrieve, similarity
from unloc_core.preprocess import frame_modality
from unloc_core.sensors import Modality
from unloc_stream.batch.estimate_sink import Combination
from unloc_stream.batch.report import Track
from unloc_stream.batch.samples import SampleGroup, iter_sample_inputs, read_samples
from unloc_stream.errors import UnlocError
from unloc_stream.progress import Progress

RATIO_FLOOR_M = 0.5
"""A baseline error below this counts as this in the model / baseline ratio (sub-decimetre noise)."""


class DescriptorFactory:
    """Picklable factory of the descriptor function run in decoder processes."""

    def __init__(self, settings: DescriptorSettings | None = None) -> None:
        self.settings = settings or DescriptorSettings()

    def __call__(self) -> Callable[[str, Any], tuple[Modality, np.ndarray]]:
        """(sensor, frame) → (the frame's modality, its descriptor)."""
        settings = self.settings
        return lambda sensor, frame: (frame_modality(frame, sensor), describe(sensor, frame, settings))


def _descriptors(path: Path, samples: list[SampleGroup], sensors: Sequence[str], workers: int,
                 quiet: bool, modalities: dict[str, Modality]) -> dict[str, tuple[list[int], np.ndarray]]:
    """{sensor: (indices into `samples` that have it, stacked descriptors)}; each sensor's modality goes
    into `modalities`."""
    rows: dict[str, list[int]] = {s: [] for s in sensors}
    descs: dict[str, list[np.ndarray]] = {s: [] for s in sensors}
    position = {g.index: i for i, g in enumerate(samples)}
    with Progress(f"baseline {path.name}: descriptors", total=len(samples), unit="samples",
                  enabled=not quiet) as bar:
        for group, inputs in iter_sample_inputs(path, samples, sensors, DescriptorFactory(), workers):
            for s, (modality, d) in inputs.items():
                modalities[s] = modality
                rows[s].append(position[group.index])
                descs[s].append(d)
            bar.update(1)
    return {s: (rows[s], np.stack(descs[s])) for s in sensors if rows[s]}


def baseline_tracks(path: Path, samples: list[SampleGroup], database: Sequence[Path],
                    combos: Sequence[Combination], workers: int = 0, quiet: bool = True
                    ) -> dict[str, Track]:
    """One track per combination: each sample of `path` at the pose of its best database sample.

    Only samples that have every sensor of a combination are placed for it (in the query and in the
    database), so each combination is scored on the samples the model's is.
    """
    sensors = sorted({s for c in combos for s in c.sensors})
    db_groups: list[SampleGroup] = []
    db_desc: dict[str, list[tuple[list[int], np.ndarray]]] = {s: [] for s in sensors}
    modalities: dict[str, Modality] = {}
    for f in database:
        f = Path(f)
        groups = read_samples(f)
        offset = len(db_groups)
        db_groups += groups
        for s, (rows, d) in _descriptors(f, groups, sensors, workers, quiet, modalities).items():
            db_desc[s].append(([offset + r for r in rows], d))
    q_desc = _descriptors(Path(path), samples, sensors, workers, quiet, modalities)
    db_pos = np.stack([g.position for g in db_groups])
    db_quat = np.stack([g.orientation for g in db_groups])
    tracks: dict[str, Track] = {}
    for combo in combos:
        missing = [s for s in combo.sensors if not db_desc.get(s) or s not in q_desc]
        if missing:
            raise UnlocError(f"baseline: no frames of {', '.join(missing)} in the database or in {path}")
        q_ok = set(range(len(samples)))
        for s in combo.sensors:
            q_ok &= set(q_desc[s][0])
        db_ok = set(range(len(db_groups)))
        for s in combo.sensors:
            db_ok &= {r for rows, _ in db_desc[s] for r in rows}
        queries, keys = sorted(q_ok), sorted(db_ok)
        if not queries or not keys:
            continue
        sims = {}
        for s in combo.sensors:
            q_rows, q_d = q_desc[s]
            q_at = {r: i for i, r in enumerate(q_rows)}
            db_rows = [r for rows, _ in db_desc[s] for r in rows]
            db_d = np.concatenate([d for _, d in db_desc[s]])
            db_at = {r: i for i, r in enumerate(db_rows)}
            sims[s] = similarity(modalities[s], q_d[[q_at[r] for r in queries]],
                                 db_d[[db_at[r] for r in keys]])
        best = np.asarray(keys)[retrieve(sims, combo.sensors).best]
        tracks[combo.name] = Track(
            combo.name,
            np.array([samples[r].timestamp_ns for r in queries], dtype=np.int64),
            np.stack([samples[r].position for r in queries]),
            np.stack([samples[r].orientation for r in queries]),
            db_pos[best],
            db_quat[best],
            np.array([samples[r].index for r in queries], dtype=np.int64),
        )
    return tracks


def ratio(model_m: float, baseline_m: float) -> float:
    """Model error over the baseline's, the baseline floored at RATIO_FLOOR_M."""
    return float(model_m) / max(float(baseline_m), RATIO_FLOOR_M)
