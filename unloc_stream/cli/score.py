"""Score UnLoc offline: run a model over every common-ground-truth sample of an MCAP file in batches and
write one unloc.PoseEstimate and one foxglove.PoseInFrame channel per sensor combination (fused and per
sensor, or the paper's Table II combinations with --ablation) beside the ground truth, plus a report
(tables as in the paper, RMSE/MAE per axis, plots, TUM files). Without --model, score the
/unloc/estimate/* channels already in the file (a live recording) against the ground truth.
Several files are several sequences: a report row each and one for all (unloc_stream.batch.score_many),
shardable with torchrun."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from unloc_stream.cli.arguments import (
    add_device_argument,
    add_fusion_argument,
    add_list_argument,
    add_quiet_argument,
    add_refine_argument,
    settings_from_args,
)

if TYPE_CHECKING:
    from unloc_stream.batch.evaluation import ScoreSettings
    from unloc_stream.batch.report import Track

EXAMPLES = """examples:
  unloc score test.mcap --model model.pt -o scored.mcap --report report/
  unloc score test.mcap --model model.pt -o scored.mcap --sensors L1,C1,R
  unloc score test.mcap --model model.pt --report ablation/ --ablation
  unloc score test.mcap --model model.pt --report r/ --combinations L1,C2,L1+C1+R,all --baseline train.mcap
  unloc score test.mcap --model model.pt --report regression/ --refine none
  unloc score test.mcap --model model.pt --report equal/ --fusion mean
  unloc score poses.mcap --truth test.mcap --report live_report/
  unloc score seq1.mcap seq2.mcap seq3.mcap --model model.pt -o scored/ --report table1/
  torchrun --nproc-per-node 4 -m unloc_stream score seq*.mcap --model model.pt --report table1/
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `unloc score`."""
    parser.add_argument(
        "files",
        nargs="+",
        type=Path,
        metavar="FILE.mcap",
        help="converted drive (with --model) or a file of recorded estimates (without); several files are "
        "several sequences: -o is then a folder, and --report gets a row per sequence and one for all",
    )
    parser.add_argument("--model", type=Path, metavar="CKPT", help="checkpoint to run over the samples")
    parser.add_argument(
        "-o",
        "--output",
        type=Path,
        metavar="SCORED.mcap",
        help="write the estimates and the ground truth here (with --model)",
    )
    parser.add_argument(
        "--report", type=Path, metavar="DIR", help="write report.md, report.json, plots, TUM files"
    )
    group = parser.add_mutually_exclusive_group()
    group.add_argument(
        "--sensors",
        metavar="L1,C1,R",
        help="sensors to fuse (names or short names); default: every sensor of both model and file",
    )
    group.add_argument(
        "--ablation",
        action="store_true",
        help="score the paper's Table II combinations (L1, L2, C1, R, L1+C1+R, L2+C2+R, L1+L2+R, all)",
    )
    group.add_argument(
        "--combinations",
        metavar="L1,C2,L1+C1+R,all",
        help="score these combinations (comma-separated; sensors joined by +; all = every sensor)",
    )
    parser.add_argument(
        "--truth",
        type=Path,
        metavar="SOURCE.mcap",
        help="without --model: take the ground truth from this file instead of FILE",
    )
    _add_run_arguments(parser)
    parser.add_argument("--no-plots", action="store_true", help="report without PNG plots")
    parser.add_argument("--force", action="store_true", help="replace an existing -o SCORED.mcap")
    add_quiet_argument(parser)



def _add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """Batching, decoder processes, device and threads, fusion, refinement and the baseline."""
    parser.add_argument("--batch-size", type=int, default=8, help="samples per network batch")
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="decoder processes (default: all cores but one; 0 decodes in the main process)",
    )
    add_device_argument(parser)
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads on the CPU (default: all cores but one per decoder, at least one)",
    )
    add_fusion_argument(parser)
    add_refine_argument(parser)
    add_list_argument(
        parser, "--baseline", "TRAIN.mcap,...",
        "also score a place-recognition baseline on the same samples: each sample placed at the pose "
        "of the most similar sample of these files (comma-separated) by a classical descriptor (Scan "
        "Context, radar polar, image thumbnail); the report gives both and their ratio",
    )


def run(args: argparse.Namespace) -> int:
    """Score one file, or several (unloc_stream.batch.score_many: a report row per sequence, shardable with
    torchrun)."""
    from unloc_stream.batch.evaluation import ScoreSettings

    s = settings_from_args(ScoreSettings, args)
    if len(s.files) > 1:
        from unloc_stream.batch.score_many import score_many

        score_many(s, score_and_print)
    else:
        score_and_print(s, s.report)
    return 0


def score_and_print(s: ScoreSettings, shown_report: Path | None) -> dict[str, Track]:
    """Score one file (unloc_stream.batch.evaluation.evaluate), print the summary table and what was
    written (the report as `shown_report`, where it ends up); the tracks scored."""
    from unloc_stream.batch.evaluation import evaluate

    done = evaluate(s)
    print_table(done.stats, done.baseline_stats)
    if done.baseline_stats:
        print("baseline: place recognition on the same samples (database: "
              f"{', '.join(f.name for f in s.baseline or ())}); ratio = model / max(baseline, 0.5 m)")
    if done.meta.get("fusion"):
        print(f"fusion: {done.meta['fusion']}")
    for note in done.result.notes:
        print(f"note: {note}")
    if s.output is not None:
        print(f"wrote {s.output}")
    if shown_report is not None:
        print(f"wrote {shown_report}/report.md")
    return done.result.tracks


def print_table(stats: dict, bstats: dict) -> None:
    """One line per combination: samples, mean and median errors (and the baseline's beside them)."""
    from unloc_stream.batch.baseline import ratio

    head = ("combination", "samples", "mean t (m)", "median t", "mean r (°)", "median r")
    line = f"{head[0]:<14} {head[1]:>7} {head[2]:>10} {head[3]:>9} {head[4]:>10} {head[5]:>9}"
    print(line + (f" {'baseline t':>10} {'ratio':>6} {'baseline r':>10}" if bstats else ""))
    for name, s in stats.items():
        line = (f"{name:<14} {s.count:>7} {s.translation_m.mean:>10.3f} {s.translation_m.median:>9.3f} "
                f"{s.rotation_deg.mean:>10.3f} {s.rotation_deg.median:>9.3f}")
        if name in bstats:
            b = bstats[name]
            r = ratio(s.translation_m.mean, b.translation_m.mean)
            line += f" {b.translation_m.mean:>10.3f} {r:>6.2f} {b.rotation_deg.mean:>10.3f}"
        print(line)
