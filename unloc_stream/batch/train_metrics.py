"""Per-epoch training metrics a user can plot: TensorBoard event files and a CSV beside the checkpoint.

`model.pt` gets `model.pt.metrics.csv` (one row per epoch) and `model.pt.tensorboard/` (event files for
`tensorboard --logdir model.pt.tensorboard`). A resumed run keeps the rows of the epochs it continues
and drops later ones (a run cut short after its CSV but before its checkpoint), so neither shows an
epoch twice.
"""

from __future__ import annotations

import csv
import io
import math
import os
import shutil
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

from unloc_stream.errors import FormatError, OutputError, os_reason

CSV_SUFFIX = ".metrics.csv"
EVENTS_SUFFIX = ".tensorboard"
SENSOR_FIELDS = ("t_mean_m", "t_median_m", "r_mean_deg", "r_median_deg")
"""The per-sensor validation errors written each epoch (keys of `unloc_core.trainer.error_summary`)."""


def metrics_paths(checkpoint: Path) -> tuple[Path, Path]:
    """The CSV file and the TensorBoard folder of a checkpoint."""
    return (checkpoint.with_name(checkpoint.name + CSV_SUFFIX),
            checkpoint.with_name(checkpoint.name + EVENTS_SUFFIX))


def epoch_scalars(
    train_loss: float,
    val_loss: float | None,
    validation: Mapping[str, Mapping[str, float]],
    lr: float,
    loss_weights: tuple[float, float],
    samples_per_s: float,
) -> dict[str, float]:
    """One epoch's figures under their TensorBoard tags (`train/loss`, `val/L1/t_mean_m`, ...)."""
    from unloc_stream.rig import default_sensors

    short_name = default_sensors().short_name

    out = {"train/loss": float(train_loss), "train/lr": float(lr),
           "train/samples_per_s": float(samples_per_s),
           "loss_weights/s_t": float(loss_weights[0]), "loss_weights/s_r": float(loss_weights[1])}
    if val_loss is not None:
        out["val/loss"] = float(val_loss)
    for sensor, errors in validation.items():
        for key in SENSOR_FIELDS:
            if key in errors:
                out[f"val/{short_name(sensor)}/{key}"] = float(errors[key])
    return out


class MetricsLog:
    """Writes each epoch's scalars to the CSV (rewritten whole, atomically) and the event files
    (tensorboard's own event-file writer, one scalar summary per tag).

    `resume_epoch` > 0 continues a run: the CSV keeps its rows up to that epoch and TensorBoard purges
    later steps; 0 starts anew and removes an earlier run's CSV and events (at the first write, so a
    run that fails before saving an epoch leaves the earlier files as they were).
    """

    def __init__(self, checkpoint: Path, resume_epoch: int = 0) -> None:
        self.csv_path, self.events_dir = metrics_paths(Path(checkpoint))
        self.resume_epoch = resume_epoch
        self.rows: list[dict[str, float]] = []
        self.writer = None  # opened by the first write: a run that saves no epoch leaves no metrics

    def _open(self) -> None:
        from tensorboard.compat.proto.event_pb2 import Event, SessionLog
        from tensorboard.summary.writer.event_file_writer import EventFileWriter

        try:
            if self.resume_epoch > 0:
                self.rows = [r for r in _read_rows(self.csv_path) if r["epoch"] <= self.resume_epoch]
            else:
                self.csv_path.unlink(missing_ok=True)
                shutil.rmtree(self.events_dir, ignore_errors=True)
            self.events_dir.mkdir(parents=True, exist_ok=True)
            self.writer = EventFileWriter(str(self.events_dir), flush_secs=30)
            if self.resume_epoch:  # TensorBoard drops the earlier files' points from this step on
                self.writer.add_event(Event(wall_time=time.time(), step=self.resume_epoch + 1,
                                            session_log=SessionLog(status=SessionLog.START)))
        except OSError as exc:
            raise OutputError(f"{self.events_dir}: cannot write the training metrics: {os_reason(exc)}"
                             ) from None

    def write(self, epoch: int, step: int, scalars: Mapping[str, float]) -> None:
        """Add one epoch: a CSV row (epoch, optimiser steps, every tag) and a TensorBoard point per tag."""
        from tensorboard.compat.proto.event_pb2 import Event
        from tensorboard.compat.proto.summary_pb2 import Summary

        if self.writer is None:
            self._open()
        values = [Summary.Value(tag=tag, simple_value=float(value)) for tag, value in scalars.items()]
        self.writer.add_event(Event(wall_time=time.time(), step=epoch, summary=Summary(value=values)))
        self.writer.flush()
        self.rows = [r for r in self.rows if r["epoch"] < epoch]
        self.rows.append({"epoch": float(epoch), "step": float(step), **scalars})
        columns = _columns(self.rows)
        text = io.StringIO()
        out = csv.DictWriter(text, columns, restval="", lineterminator="\n")
        out.writeheader()
        for row in self.rows:
            out.writerow({k: _cell(k, v) for k, v in row.items()})
        tmp = self.csv_path.with_name(self.csv_path.name + ".partial")
        try:
            tmp.write_text(text.getvalue())
            os.replace(tmp, self.csv_path)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise OutputError(f"{self.csv_path}: cannot write the training metrics: {os_reason(exc)}"
                             ) from None

    def close(self) -> None:
        """Flush and close the event file."""
        if self.writer is not None:
            self.writer.close()


def _columns(rows: Sequence[Mapping[str, float]]) -> list[str]:
    """epoch and step first, then every tag in the order it first appeared."""
    columns = ["epoch", "step"]
    for row in rows:
        columns += [k for k in row if k not in columns]
    return columns


def _cell(key: str, value: float) -> str:
    return str(int(value)) if key in ("epoch", "step") else repr(float(value))


def _read_rows(path: Path) -> list[dict[str, float]]:
    """The rows of an earlier run's CSV (none when it is missing); FormatError on a damaged one."""
    if not path.is_file():
        return []
    rows = []
    with path.open(newline="") as f:
        for line, row in enumerate(csv.DictReader(f), start=2):
            try:
                values = {k: float(v) for k, v in row.items() if k is not None and v not in ("", None)}
            except ValueError:
                raise FormatError(f"{path}: line {line}: a value is not a number") from None
            if not math.isfinite(values.get("epoch", math.nan)):
                raise FormatError(f"{path}: line {line}: no epoch")
            rows.append(values)
    return rows
