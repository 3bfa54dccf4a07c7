"""Convert a raw dataset folder (Oxford Radar RobotCar, Apollo-SouthBay, KITTI odometry, a PCD folder) into
one MCAP file with every sensor, the calibration on /tf_static and the common ground truth (a pose per
sensor frame on /ground_truth/<sensor> and the sample groups on /unloc/samples). Frames are decoded in
parallel worker processes; the same input gives a byte-identical file."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

EXAMPLES = """examples:
  unloc convert oxford ~/data/2019-01-10-14-36-48-radar-oxford-10k -o drive.mcap
  unloc convert oxford SEQ -o part.mcap --sensors radar,L1,C1 --start 60 --duration 30 --radar-cartesian
  unloc convert kitti ~/kitti/dataset/sequences/00 --poses ~/kitti/dataset/poses/00.txt -o kitti00.mcap
  unloc convert pcd ~/perth/scans --poses poses.txt --pose-format tum -o perth.mcap --skip-bad
  unloc convert apollo ~/apollo/SunnyvaleBigloop/2018-10-03 -o apollo.mcap --compression zstd  # smallest
"""


def default_jobs() -> int:
    """Decoder processes by default: one per core this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Common options, then each dataset's own group."""
    from unloc_stream.datasets import registry

    datasets = registry()
    parser.add_argument("dataset", choices=sorted(datasets), help="layout of the source folder")
    parser.add_argument(
        "src", type=Path, help="the dataset folder (an Oxford sequence, an Apollo session, ...)"
    )
    parser.add_argument("-o", "--output", type=Path, required=True, help="the MCAP file to write")
    parser.add_argument("--force", action="store_true", help="replace the output file if it exists")
    parser.add_argument(
        "--sensors",
        default=None,
        help="comma-separated sensors to convert (names or L1 L2 C1 C2 C3 R); default all",
    )
    parser.add_argument(
        "--start",
        type=float,
        default=0.0,
        metavar="S",
        help="skip the first S seconds (from the first frame of the selected sensors)",
    )
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="convert only S seconds")
    parser.add_argument(
        "--skip-bad",
        action="store_true",
        help="skip bad frames or rows (counted in the end summary) instead of stopping",
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=argparse.SUPPRESS,  # resolved per dataset in run()
        metavar="N",
        help="decoder processes besides the writing one (0: decode in the writing process). Default: "
        f"one per core ({default_jobs()} here), as the writer needs under half a core; 0 for kitti, whose "
        "scans need no decoding",
    )
    parser.add_argument(
        "--compression",
        choices=("zstd", "lz4", "none"),
        default="none",
        help="MCAP chunk compression: sensor payloads barely compress, and lz4 cost 2.5x the writer's "
        "time for 3-12%% smaller files; zstd gives the smallest",
    )
    parser.add_argument(
        "--zstd-level",
        type=int,
        default=None,
        metavar="N",
        help="zstd's level with --compression zstd (default 3, zstd's own; 1 is 2-3x as fast for "
        "files about 5%% larger, 19 smaller and much slower)",
    )
    parser.add_argument(
        "--chunk-size",
        type=int,
        default=4 * 1024 * 1024,
        metavar="BYTES",
        help="MCAP chunk size (chunks close on size only, for byte-identical output)",
    )
    parser.add_argument(
        "--max-gap",
        type=float,
        default=1.0,
        metavar="S",
        help="a sample pairs frames at most S seconds from the anchor frame (0: no limit)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress line and no summary")
    for cls in datasets.values():
        cls.add_arguments(parser)


NOT_RECORDED = frozenset({"src", "output", "quiet", "force", "jobs", "command", "_run", "dataset", "sensors",
                          "start", "duration", "skip_bad", "max_gap"})
"""Options that do not change the file (or are recorded above under their own names)."""


def recorded_options(options: dict[str, object]) -> dict[str, object]:
    """The conversion's other options for `unloc/convert.json`: a path as its file name (the bytes must
    not depend on where the data lies), the rest as given."""
    out: dict[str, object] = {}
    for key, value in sorted(options.items()):
        if key in NOT_RECORDED or callable(value):
            continue
        out[key] = value.name if isinstance(value, Path) else value
    return out


def run(args: argparse.Namespace) -> int:
    """Convert args.src with the chosen dataset's converter and print the summary."""
    from unloc_stream import heap
    from unloc_stream.datasets import get_dataset
    from unloc_stream.datasets.base import Attachment, ConvertOptions
    from unloc_stream.datasets.pipeline import convert_listing
    from unloc_stream.errors import UnlocError
    from unloc_stream.mcap_writer import DEFAULT_ZSTD_LEVEL, check_zstd_option, refuse_existing

    refuse_existing(args.output, args.force)
    requested_jobs = getattr(args, "jobs", None)
    if requested_jobs is not None and requested_jobs < 0:
        raise UnlocError(f"--jobs {requested_jobs}: must be 0 (decode in the writing process) or more")
    if args.duration is not None and not args.duration > 0:
        raise UnlocError(f"--duration {args.duration}: must be positive")
    if not args.start >= 0:
        raise UnlocError(f"--start {args.start}: must be 0 or more seconds")
    if not args.max_gap >= 0:
        raise UnlocError(f"--max-gap {args.max_gap}: must be 0 (no limit) or more seconds")
    if args.chunk_size < 1:
        raise UnlocError(f"--chunk-size {args.chunk_size}: must be at least 1 byte")
    check_zstd_option(args.compression, args.zstd_level)
    args.zstd_level = DEFAULT_ZSTD_LEVEL if args.zstd_level is None else args.zstd_level
    sensors = None
    if args.sensors:
        sensors = tuple(s.strip() for s in args.sensors.split(",") if s.strip())
    options = ConvertOptions(
        sensors=sensors,
        start_s=args.start,
        duration_s=args.duration,
        skip_bad=args.skip_bad,
        extra=vars(args),
    )
    heap.retain_freed_memory()  # the frames decoded or written here reuse their pages
    cls = get_dataset(args.dataset)
    jobs = requested_jobs if requested_jobs is not None else (default_jobs() if cls.decode_in_workers else 0)
    dataset = cls(args.src, options)
    try:
        listing = dataset.list()
    except ValueError as exc:  # a pose table that breaks the geometry (degenerate rotation, ...)
        raise UnlocError(f"{args.src}: {exc}") from None
    # Always one attachment: what was converted and how (no wall-clock time, so the bytes stay the same).
    facts = {
        "dataset": args.dataset,
        "source": args.src.resolve().name,
        "sensors": list(sensors or []),
        "start_s": args.start,
        "duration_s": args.duration,
        "skip_bad": args.skip_bad,
        "max_gap_s": args.max_gap,
        "ground_truth": listing.trajectory.source if listing.trajectory else None,
        "options": recorded_options(vars(args)),
    }
    listing.attachments.insert(
        0, Attachment("unloc/convert.json", json.dumps(facts, sort_keys=True).encode(), "application/json")
    )
    summary = convert_listing(
        listing,
        args.output,
        options,
        jobs=jobs,
        compression=args.compression,
        zstd_level=args.zstd_level,
        chunk_size=args.chunk_size,
        max_gap_s=args.max_gap,
        progress=not args.quiet,
    )
    if not args.quiet:
        for line in summary.lines():
            print(line, file=sys.stderr)
    if summary.samples == 0:
        why = ("no frame falls within the pose table's times (check --time-unit and the table)"
               if listing.trajectory is not None else "the source has no ground truth")
        print(f"unloc convert: warning: {args.output}: 0 samples, so nothing to train or score on: {why}",
              file=sys.stderr)
    return 0
