"""Score UnLoc offline: run a model over every common-ground-truth sample of an MCAP file in batches and
write one unloc.PoseEstimate and one foxglove.PoseInFrame channel per sensor combination (fused and per
sensor, or the paper's Table II combinations with --ablation) beside the ground truth, plus a report
(tables as in the paper, RMSE/MAE per axis, plots, TUM files). Without --model, score the
/unloc/estimate/* channels already in the file (a live recording) against the ground truth."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from unloc_stream.cli import (
    add_device_argument,
    add_fusion_argument,
    add_list_argument,
    add_quiet_argument,
    add_refine_argument,
    check_device,
)
from unloc_stream.errors import UnlocError

if TYPE_CHECKING:
    from unloc_stream.report import Track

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
    parser.add_argument("--no-plots", action="store_true", help="report without PNG plots")
    parser.add_argument("--force", action="store_true", help="replace an existing -o SCORED.mcap")
    add_quiet_argument(parser)


def run(args: argparse.Namespace) -> int:
    """Score one file, or several (unloc_stream.score_many: a report row per sequence, shardable with
    torchrun)."""
    if len(args.files) > 1:
        from unloc_stream.score_many import score_many

        return score_many(args, score_one)
    args.file = args.files[0]
    score_one(args)
    return 0


def score_one(args: argparse.Namespace) -> dict[str, Track]:
    """Score `args.file`, write the outputs, print the summary table; the tracks scored."""
    from unloc_core.sensors import resolve_sensors
    from unloc_stream import scoring
    from unloc_stream.mcap_writer import refuse_existing
    from unloc_stream.report import build_report, check_report_dir, write_report
    from unloc_stream.samples import default_workers

    if args.batch_size < 1:
        raise UnlocError(f"--batch-size must be >= 1, got {args.batch_size}")
    if args.model is None:
        if args.output is not None:
            raise UnlocError(
                "-o/--output needs --model (without a model the estimates are already in the file)"
            )
        model_only = (("--sensors", args.sensors), ("--ablation", args.ablation),
                      ("--combinations", args.combinations),
                      ("--fusion", args.fusion != "auto"), ("--refine", args.refine != "auto"),
                      ("--baseline", args.baseline))
        given = [flag for flag, used in model_only if used]
        if given:
            raise UnlocError(f"{'/'.join(given)} need --model")
        if args.report is None:
            raise UnlocError("without --model give --report DIR")
        check_report_dir(args.report)
        result = scoring.score_recorded(args.file, args.truth)
        meta: dict[str, object] = {"estimates": str(args.file), "truth": str(args.truth or args.file)}
    else:
        if args.truth is not None:
            raise UnlocError("--truth is for scoring recorded estimates without --model")
        if args.output is None and args.report is None:
            raise UnlocError("give -o SCORED.mcap and/or --report DIR")
        if args.report is not None:
            check_report_dir(args.report)
        if args.output is not None and args.output.resolve() == args.file.resolve():
            raise UnlocError(f"{args.output}: the output would overwrite the input")
        if args.output is not None:
            refuse_existing(args.output, args.force)
        check_device(args.device)
        try:
            sensors = list(resolve_sensors(args.sensors)) if args.sensors else None
        except ValueError as exc:
            raise UnlocError(f"--sensors: {exc}") from None
        workers = default_workers() if args.workers is None else max(0, args.workers)
        result = scoring.score_with_model(
            args.file,
            args.model,
            args.output,
            sensors=sensors,
            ablation=args.ablation,
            batch_size=args.batch_size,
            workers=workers,
            device=args.device,
            progress=not args.quiet,
            threads=args.threads,
            fusion=args.fusion,
            refine=args.refine,
            combinations=[c.strip() for c in args.combinations.split(",") if c.strip()]
            if args.combinations else None,
        )
        meta = {
            "source": str(args.file),
            "model": str(args.model),
            "samples": result.samples,
            "fusion": result.fusion,
            "refine": result.refine,
            "scoring samples/s": round(result.samples_per_s, 2),
            "inference samples/s": round(result.samples / max(result.inference_seconds, 1e-9), 2),
        }
    if result.world_frame:
        meta["world frame"] = result.world_frame
    baseline = None
    if args.baseline:
        from unloc_stream.baseline import baseline_tracks
        from unloc_stream.samples import read_samples

        args.baseline = [Path(f) for f in args.baseline]
        for f in args.baseline:
            if not f.is_file():
                raise UnlocError(f"--baseline {f}: no such file")
        baseline = baseline_tracks(args.file, read_samples(args.file), args.baseline, result.combinations,
                                   workers, args.quiet)
        meta["baseline database"] = [str(f) for f in args.baseline]
    if result.notes:
        meta["notes"] = list(result.notes)
    if args.report is not None:
        try:
            stats = write_report(
                args.report, result.tracks, sequence=args.file.stem, meta=meta, plots=not args.no_plots,
                world_frame=result.world_frame,
                baseline=baseline,
            )
        except BaseException:  # Ctrl-C or a failure while reporting: the run leaves neither output
            if args.output is not None:
                args.output.unlink(missing_ok=True)
            raise
    else:
        stats = build_report(result.tracks)
    bstats = build_report(baseline) if baseline else {}
    head = ("combination", "samples", "mean t (m)", "median t", "mean r (°)", "median r")
    line = f"{head[0]:<14} {head[1]:>7} {head[2]:>10} {head[3]:>9} {head[4]:>10} {head[5]:>9}"
    print(line + (f" {'baseline t':>10} {'ratio':>6} {'baseline r':>10}" if bstats else ""))
    for name, s in stats.items():
        line = (f"{name:<14} {s.count:>7} {s.translation_m.mean:>10.3f} {s.translation_m.median:>9.3f} "
                f"{s.rotation_deg.mean:>10.3f} {s.rotation_deg.median:>9.3f}")
        if name in bstats:
            from unloc_stream.baseline import ratio

            b = bstats[name]
            r = ratio(s.translation_m.mean, b.translation_m.mean)
            line += f" {b.translation_m.mean:>10.3f} {r:>6.2f} {b.rotation_deg.mean:>10.3f}"
        print(line)
    if bstats:
        print("baseline: place recognition on the same samples (database: "
              f"{', '.join(f.name for f in args.baseline)}); ratio = model / max(baseline, 0.5 m)")
    if meta.get("fusion"):
        print(f"fusion: {meta['fusion']}")
    for note in result.notes:
        print(f"note: {note}")
    if args.output is not None:
        print(f"wrote {args.output}")
    if args.report is not None:
        print(f"wrote {getattr(args, 'report_shown', args.report)}/report.md")
    return result.tracks
