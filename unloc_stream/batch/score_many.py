"""Several sequences scored in one run (`unloc score A.mcap B.mcap ...`, `score_many(ScoreSettings(...))`):
one row each in the Tables I/II layout and a row for all of them pooled, shardable across the processes of
a `torchrun` launch.

Each sequence is scored on its own, exactly as a single file is, into `DIR/<stem>/` (a full report) and
`OUT/<name>` (the scored MCAP file, with -o OUT a folder). The merged `DIR/report.md` and
`DIR/report.json` are built from the sequences' TUM files (written with 17 significant digits, so the
pooled figures are those of the in-memory poses), which lets rank 0 merge what other ranks scored.
Nothing is left behind when any sequence fails: no report, no scored file.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from unloc_stream.batch.evaluation import ScoreSettings
from unloc_stream.batch.report import Track
from unloc_stream.errors import ConfigError, FormatError, InputError, OutputError

ScoreOne = Callable[[ScoreSettings, Path | None], dict[str, Track]]
"""Scores the settings of one sequence and gives its tracks; the second argument is the folder its report
ends up in (it is written to a staging folder first), for what the caller prints."""


def evaluate_tracks(settings: ScoreSettings, shown_report: Path | None) -> dict[str, Track]:
    """One sequence scored by unloc_stream.batch.evaluation.evaluate, printing nothing."""
    from unloc_stream.batch.evaluation import evaluate

    return evaluate(settings).result.tracks


def check_sequences(files: list[Path], output: Path | None, force: bool) -> list[Path]:
    """The scored file of each input under -o OUT (a folder; [] without -o); ConfigError on two inputs
    of one name or an input given twice, OutputError on a scored file that exists (without --force)."""
    from unloc_stream.mcap.writer import refuse_existing

    resolved = [f.resolve() for f in files]
    for i, f in enumerate(files):
        if resolved[i] in resolved[:i]:
            raise ConfigError(f"{f}: given twice")
        if f.stem in [g.stem for g in files[:i]]:
            raise ConfigError(f"{f}: another input has the name {f.stem!r}; each sequence needs its own name "
                             "(its report folder and scored file are named after it)")
    if output is None:
        return []
    if output.exists() and not output.is_dir():
        raise OutputError(f"-o {output}: with several files -o names a folder for the scored files; "
                         "this is a file")
    outs = [output / f.name for f in files]
    for f, out in zip(files, outs, strict=True):
        if out.resolve() == f.resolve():
            raise OutputError(f"{out}: the output would overwrite the input")
        refuse_existing(out, force)
    return outs


def tracks_from_report(seq_dir: Path) -> dict[str, Track]:
    """Every combination's track of one sequence's report, read back from its TUM files."""
    from unloc_stream.batch.report import file_label, read_tum

    try:
        doc = json.loads((seq_dir / "report.json").read_text())
    except OSError as exc:
        raise InputError(f"{seq_dir / 'report.json'}: cannot read it ({exc})") from None
    except ValueError as exc:
        raise FormatError(f"{seq_dir / 'report.json'}: cannot read it ({exc})") from None
    truth_t, truth_p, truth_q = read_tum(seq_dir / "truth.tum")
    by_time = {int(t): i for i, t in enumerate(truth_t)}
    out: dict[str, Track] = {}
    for name in doc.get("combinations", {}):
        label = file_label(name)
        stamps, t_est, q_est = read_tum(seq_dir / f"estimate_{label}.tum")
        own = seq_dir / f"truth_{label}.tum"
        if own.is_file():
            _, t_true, q_true = read_tum(own)
        else:
            try:
                rows = np.array([by_time[int(t)] for t in stamps], dtype=np.int64)
            except KeyError:
                raise FormatError(f"{seq_dir}: estimate_{label}.tum has times that truth.tum lacks") from None
            t_true, q_true = truth_p[rows], truth_q[rows]
        out[name] = Track(name, stamps, t_true, q_true, t_est, q_est)
    return out


def pooled(sequences: dict[str, dict[str, Track]]) -> dict[str, Track]:
    """One track per combination holding every sequence's samples (the `all` row)."""
    names: list[str] = []
    for tracks in sequences.values():
        names += [n for n in tracks if n not in names]
    out = {}
    for name in names:
        parts = [tracks[name] for tracks in sequences.values() if name in tracks]
        out[name] = Track(name, *(np.concatenate([getattr(p, f) for p in parts])
                                  for f in ("timestamps_ns", "t_true", "q_true", "t_est", "q_est")))
    return out


def merged_markdown(sequences: dict[str, dict[str, Track]], meta: dict[str, object]
                    ) -> tuple[str, dict, list[str]]:
    """report.md and report.json of several sequences: a Tables I/II row each and the pooled `all` row,
    then the pooled statistics per combination; and that table's lines."""
    from unloc_stream.batch.report import build_report, combination_json, combination_table, sequence_row

    stats = {seq: build_report(tracks) for seq, tracks in sequences.items()}
    whole = build_report(pooled(sequences))
    names = list(whole)
    out = [f"# UnLoc scoring report: {len(sequences)} sequences", ""]
    for key, value in meta.items():
        text = "; ".join(map(str, value)) if isinstance(value, list | tuple) else str(value)
        out.append(f"- {key}: {text}")
    table = ["| Seq | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    table += [sequence_row(seq, s, names) for seq, s in stats.items()]
    table.append(sequence_row("all", whole, names))
    out += ["", "## Mean translation (m) and rotation (deg) error per sequence (layout of the paper's "
            "Tables I and II)", "", *table, "",
            "`all`: every sample of every sequence together (a mean over samples, so a longer sequence "
            "weighs more), `–`: a combination the sequence could not score.", "",
            "## All sequences, per combination", "", *combination_table(whole), "", "## Sequences", ""]
    out += [f"- [{seq}]({seq}/report.md): {max(s.count for s in stats[seq].values())} samples"
            for seq in sequences]
    doc = {
        "title": f"UnLoc scoring report: {len(sequences)} sequences",
        "meta": {k: (v if isinstance(v, int | float | str | bool | list | dict) else str(v))
                 for k, v in meta.items()},
        "sequences": {seq: {n: combination_json(v) for n, v in s.items()} for seq, s in stats.items()},
        "combinations": {n: combination_json(v) for n, v in whole.items()},
        "files": ["report.md", "report.json", *[f"{seq}/" for seq in sequences]],
    }
    return "\n".join(out) + "\n", doc, table


def score_many(settings: ScoreSettings, score_one: ScoreOne = evaluate_tracks
               ) -> dict[str, dict[str, Track]]:
    """Score every file of `settings.files` with `score_one` (this rank's share of them under torchrun) and
    merge the reports on rank 0; the tracks of the sequences this rank scored, by sequence name."""
    from unloc_stream.batch import distributed
    from unloc_stream.batch.report import check_report_dir

    s = settings
    files: list[Path] = list(s.files)
    for f in files:
        if not f.is_file():
            raise InputError(f"{f}: no such file")
    outs = check_sequences(files, s.output, s.force)
    if s.report is not None:
        check_report_dir(s.report)
    world = distributed.world_from_env()
    distributed.start(world, "cpu")  # only collectives of small flags; the network runs where --device says
    distributed.use_local_gpu(world)
    staging = (s.report.parent / f".{s.report.name}.sequences") if s.report is not None else None
    written: list[Path] = []
    scored: dict[str, dict[str, Track]] = {}
    ok = False
    try:
        if world.main and staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
            staging.mkdir(parents=True)
        if not distributed.all_succeeded(True):
            raise InputError("another rank failed before scoring")
        if s.output is not None:
            s.output.mkdir(parents=True, exist_ok=True)
        mine = list(range(world.rank, len(files), world.size))
        for i in mine:
            one = replace(s, files=(files[i],), output=outs[i] if outs else None,
                          report=staging / files[i].stem if staging is not None else None)
            if world.distributed:
                print(f"rank {world.rank}/{world.size}: {files[i].name}", flush=True)
            shown = s.report / files[i].stem if s.report is not None else None
            scored[files[i].stem] = score_one(one, shown)
            if one.output is not None:
                written.append(one.output)
        ok = True
    finally:
        everyone = distributed.all_succeeded(ok)
        if not everyone:
            for path in written:
                path.unlink(missing_ok=True)
            if world.main and staging is not None:
                shutil.rmtree(staging, ignore_errors=True)
            if ok:  # this rank's files were fine; another's were not
                distributed.stop()
                raise InputError("another rank failed: nothing written")
            distributed.stop()
    try:
        if world.main and staging is not None:
            _publish(s, files, staging)
    finally:
        distributed.all_succeeded(True)
        distributed.stop()
    return scored


def _publish(s: ScoreSettings, files: list[Path], staging: Path) -> None:
    """Write the merged report into the staging folder beside the sequences' and move it to --report."""
    from unloc_stream.batch.report import replace_dir

    sequences = {f.stem: tracks_from_report(staging / f.stem) for f in files}
    meta: dict[str, object] = {"sequences": [f.stem for f in files], "files": [str(f) for f in files]}
    if s.model is not None:
        meta["model"] = str(s.model)
    text, doc, table = merged_markdown(sequences, meta)
    report = s.report
    assert report is not None
    try:
        (staging / "report.json").write_text(json.dumps(doc, indent=2) + "\n")
        (staging / "report.md").write_text(text)
        replace_dir(staging, report)
    except OSError as exc:
        shutil.rmtree(staging, ignore_errors=True)
        raise OutputError(f"{report}: cannot write the report: {exc.strerror}; nothing written") from None
    print("\n".join(table))
    print(f"wrote {report}/report.md")
