"""Scoring a file end to end as a library call: `evaluate(ScoreSettings(...))` localizes every sample with a
model (or takes the estimates recorded in the file), writes the scored MCAP and the report, and scores the
place-recognition baseline beside it; `unloc score` maps its arguments onto the settings and prints the table.
Several files are several sequences, scored by unloc_stream.batch.score_many.score_many with the same
settings.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from unloc_stream.errors import ConfigError, InputError, OutputError

if TYPE_CHECKING:
    from unloc_stream.batch.report import Track
    from unloc_stream.batch.scoring import ScoreResult


@dataclass(frozen=True)
class ScoreSettings:
    """What `unloc score` does; invalid values or combinations raise ConfigError naming the options."""

    files: tuple[Path, ...]
    """Converted drives (with a model) or files of recorded estimates (without); several files are several
    sequences (unloc_stream.batch.score_many)."""
    model: Path | None = None
    output: Path | None = None
    """The scored MCAP: estimates and ground truth (with a model); with several files a folder of them."""
    report: Path | None = None
    """The report folder: report.md, report.json, plots, TUM files; with several files a row per sequence
    and one for all, and each sequence's own report in a folder of its name."""
    sensors: str | None = None
    ablation: bool = False
    combinations: str | None = None
    """Comma-separated combinations, sensors joined by + (all: every sensor)."""
    truth: Path | None = None
    """Without a model: the ground truth from this file instead of `file`."""
    batch_size: int = 8
    workers: int | None = None
    device: str = "auto"
    threads: int | None = None
    fusion: str = "auto"
    refine: str = "auto"
    baseline: tuple[Path, ...] | None = None
    """Database files of the place-recognition baseline."""
    no_plots: bool = False
    force: bool = False
    quiet: bool = False

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "files", (Path(self.files),) if isinstance(self.files, str | Path)
             else tuple(Path(f) for f in self.files))
        for name in ("model", "output", "report", "truth"):
            if getattr(self, name) is not None:
                set_(self, name, Path(getattr(self, name)))
        if self.baseline is not None:
            set_(self, "baseline", tuple(Path(f) for f in self.baseline))
        if not self.files:
            raise ConfigError("no file to score given")
        if len(self.files) > 1:
            self._check_several()
        if self.batch_size < 1:
            raise ConfigError(f"--batch-size must be >= 1, got {self.batch_size}")
        if self.model is None:
            self._check_recorded()
        else:
            self._check_with_model()

    @property
    def file(self) -> Path:
        """The file of a one-file run."""
        return self.files[0]

    def _check_several(self) -> None:
        if self.truth is not None:
            raise ConfigError("--truth names the ground truth of one file of recorded estimates; "
                              "give one file with it")
        if self.output is None and self.report is None:
            raise ConfigError("give -o OUT (a folder for the scored files) and/or --report DIR")

    def _check_recorded(self) -> None:
        if self.output is not None:
            raise ConfigError(
                "-o/--output needs --model (without a model the estimates are already in the file)"
            )
        model_only = (("--sensors", self.sensors), ("--ablation", self.ablation),
                      ("--combinations", self.combinations),
                      ("--fusion", self.fusion != "auto"), ("--refine", self.refine != "auto"),
                      ("--baseline", self.baseline))
        given = [flag for flag, used in model_only if used]
        if given:
            raise ConfigError(f"{'/'.join(given)} need --model")
        if self.report is None:
            raise ConfigError("without --model give --report DIR")

    def _check_with_model(self) -> None:
        if self.truth is not None:
            raise ConfigError("--truth is for scoring recorded estimates without --model")
        if self.output is None and self.report is None:
            raise ConfigError("give -o SCORED.mcap and/or --report DIR")


@dataclass
class Evaluation:
    """What a scoring run gave: the scores, the report's statistics (and the baseline's), its facts."""

    result: ScoreResult
    stats: dict[str, Any]
    baseline_stats: dict[str, Any] = field(default_factory=dict)
    meta: dict[str, object] = field(default_factory=dict)


def _score(s: ScoreSettings) -> tuple[ScoreResult, dict[str, object], int]:
    """The estimates (by the model, or recorded in the file), the report's facts, the decoder processes."""
    from unloc_stream.batch import scoring
    from unloc_stream.batch.report import check_report_dir
    from unloc_stream.batch.samples import default_workers
    from unloc_stream.device import check_device
    from unloc_stream.mcap.writer import refuse_existing

    if s.model is None:
        assert s.report is not None
        check_report_dir(s.report)
        result = scoring.score_recorded(s.file, s.truth)
        meta: dict[str, object] = {"estimates": str(s.file), "truth": str(s.truth or s.file)}
        return result, meta, 0
    if s.report is not None:
        check_report_dir(s.report)
    if s.output is not None and s.output.resolve() == s.file.resolve():
        raise OutputError(f"{s.output}: the output would overwrite the input")
    if s.output is not None:
        refuse_existing(s.output, s.force)
    check_device(s.device)
    sensors = s.sensors or None  # names or short names, resolved against the checkpoint's sensors
    workers = default_workers() if s.workers is None else max(0, s.workers)
    result = scoring.score_with_model(
        s.file, s.model, s.output, sensors=sensors, ablation=s.ablation, batch_size=s.batch_size,
        workers=workers, device=s.device, progress=not s.quiet, threads=s.threads, fusion=s.fusion,
        refine=s.refine,
        combinations=[c.strip() for c in s.combinations.split(",") if c.strip()] if s.combinations else None,
    )
    meta = {
        "source": str(s.file),
        "model": str(s.model),
        "samples": result.samples,
        "fusion": result.fusion,
        "refine": result.refine,
        "scoring samples/s": round(result.samples_per_s, 2),
        "inference samples/s": round(result.samples / max(result.inference_seconds, 1e-9), 2),
    }
    return result, meta, workers


def _baseline(s: ScoreSettings, result: ScoreResult, workers: int) -> dict[str, Track] | None:
    """The place-recognition baseline's tracks on the same samples (None without database files)."""
    if not s.baseline:
        return None
    from unloc_stream.batch.baseline import baseline_tracks
    from unloc_stream.batch.samples import read_samples

    for f in s.baseline:
        if not f.is_file():
            raise InputError(f"--baseline {f}: no such file")
    return baseline_tracks(s.file, read_samples(s.file), list(s.baseline), result.combinations, workers,
                           s.quiet)


def evaluate(settings: ScoreSettings) -> Evaluation:
    """Score one file, write the scored MCAP and the report; a failure while reporting leaves neither
    output. Several files: unloc_stream.batch.score_many.score_many."""
    from unloc_stream.batch.report import build_report, write_report

    s = settings
    if len(s.files) != 1:
        raise ConfigError(f"evaluate() scores one file, got {len(s.files)}; score_many() scores several")
    result, meta, workers = _score(s)
    if result.world_frame:
        meta["world frame"] = result.world_frame
    baseline = _baseline(s, result, workers)
    if baseline is not None:
        meta["baseline database"] = [str(f) for f in s.baseline or ()]
    if result.notes:
        meta["notes"] = list(result.notes)
    if s.report is not None:
        try:
            stats = write_report(s.report, result.tracks, sequence=s.file.stem, meta=meta,
                                 plots=not s.no_plots, world_frame=result.world_frame, baseline=baseline,
                                 map_origin=result.map_origin)
        except BaseException:  # Ctrl-C or a failure while reporting: the run leaves neither output
            if s.output is not None:
                s.output.unlink(missing_ok=True)
            raise
    else:
        stats = build_report(result.tracks)
    return Evaluation(result, stats, build_report(baseline) if baseline else {}, meta)
