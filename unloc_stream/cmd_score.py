"""Score UnLoc offline: run a model over every common-ground-truth sample of an MCAP file in batches and
write one unloc.PoseEstimate and one foxglove.PoseInFrame channel per sensor combination (fused and per
sensor, or the paper's Table II combinations with --ablation) beside the ground truth, plus a report
(tables as in the paper, RMSE/MAE per axis, plots, TUM files). Without --model, score the
/unloc/estimate/* channels already in the file (a live recording) against the ground truth."""

from __future__ import annotations

import argparse
from pathlib import Path

from unloc_stream.cli import add_device_argument, add_fusion_argument, add_quiet_argument, check_device
from unloc_stream.errors import UnlocError

EXAMPLES = """examples:
  unloc score test.mcap --model model.pt -o scored.mcap --report report/
  unloc score test.mcap --model model.pt -o scored.mcap --sensors L1,C1,R
  unloc score test.mcap --model model.pt --report ablation/ --ablation
  unloc score test.mcap --model model.pt --report equal/ --fusion mean
  unloc score poses.mcap --truth test.mcap --report live_report/
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `unloc score`."""
    parser.add_argument(
        "file",
        type=Path,
        metavar="FILE.mcap",
        help="converted drive (with --model) or a file of recorded estimates (without)",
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
    parser.add_argument("--no-plots", action="store_true", help="report without PNG plots")
    parser.add_argument("--force", action="store_true", help="replace an existing -o SCORED.mcap")
    add_quiet_argument(parser)


def run(args: argparse.Namespace) -> int:
    """Score, write the outputs, print the summary table."""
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
        if args.sensors or args.ablation or args.fusion != "auto":
            raise UnlocError("--sensors/--ablation/--fusion need --model")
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
        )
        meta = {
            "source": str(args.file),
            "model": str(args.model),
            "samples": result.samples,
            "fusion": result.fusion,
            "scoring samples/s": round(result.samples_per_s, 2),
            "inference samples/s": round(result.samples / max(result.inference_seconds, 1e-9), 2),
        }
    if result.world_frame:
        meta["world frame"] = result.world_frame
    if result.notes:
        meta["notes"] = list(result.notes)
    if args.report is not None:
        try:
            stats = write_report(
                args.report, result.tracks, sequence=args.file.stem, meta=meta, plots=not args.no_plots,
                world_frame=result.world_frame,
            )
        except BaseException:  # Ctrl-C or a failure while reporting: the run leaves neither output
            if args.output is not None:
                args.output.unlink(missing_ok=True)
            raise
    else:
        stats = build_report(result.tracks)
    head = ("combination", "samples", "mean t (m)", "median t", "mean r (°)", "median r")
    print(f"{head[0]:<14} {head[1]:>7} {head[2]:>10} {head[3]:>9} {head[4]:>10} {head[5]:>9}")
    for name, s in stats.items():
        print(
            f"{name:<14} {s.count:>7} {s.translation_m.mean:>10.3f} {s.translation_m.median:>9.3f} "
            f"{s.rotation_deg.mean:>10.3f} {s.rotation_deg.median:>9.3f}"
        )
    if meta.get("fusion"):
        print(f"fusion: {meta['fusion']}")
    for note in result.notes:
        print(f"note: {note}")
    if args.output is not None:
        print(f"wrote {args.output}")
    if args.report is not None:
        print(f"wrote {args.report}/report.md")
    return 0
