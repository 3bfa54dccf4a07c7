"""Convert a raw dataset folder (Oxford Radar RobotCar, Apollo-SouthBay, KITTI odometry, a PCD folder) into
one MCAP file with every sensor, the calibration on /tf_static and the common ground truth (a pose per
sensor frame on /ground_truth/<sensor> and the sample groups on /unloc/samples). Frames are decoded in
parallel worker processes; the same input gives a byte-identical file."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from unloc_stream.cli.main import add_quiet_argument

if TYPE_CHECKING:
    from unloc_stream.datasets.base import Listing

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
    parser.add_argument("--follow-links", action="store_true",
                        help="read frames that symbolic links lead to outside SRC (by default such a frame "
                             "is refused: a link must not embed a file from elsewhere)")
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
    add_quiet_argument(parser, "no summary on stderr")
    for cls in datasets.values():
        cls.add_arguments(parser)


FILE_OPTIONS = ("compression", "chunk_size")
"""Common options that shape the file besides those recorded under their own names (and --zstd-level
with zstd)."""


def dataset_options(cls: type) -> list[str]:
    """The option names (argparse dests) of a dataset: its own group's and those it shares."""
    parser = argparse.ArgumentParser(add_help=False)
    cls.add_arguments(parser)
    return [a.dest for a in parser._actions] + list(cls.shared_options)


def recorded_options(options: dict[str, object], dataset: type | None = None) -> dict[str, object]:
    """The conversion's other options for `unloc/convert.json`: those that shape the file (compression,
    chunk size, zstd's level with zstd) and the chosen dataset's own, a path as its folder's or file's
    name (the bytes must not depend on where the data lies), the rest as given."""
    from unloc_stream.datasets.base import source_path

    names = list(FILE_OPTIONS)
    if options.get("compression") == "zstd":
        names.append("zstd_level")
    if dataset is not None:
        names += dataset_options(dataset)
    out: dict[str, object] = {}
    for key in sorted(set(names)):
        if key not in options:
            continue
        value = options[key]
        out[key] = source_path(value).name if isinstance(value, Path) else value
    return out


class Terminated(BaseException):
    """SIGTERM arrived (`kill`, `timeout`, `docker stop`): unwinds like Ctrl-C, so that the decoder
    processes stop and no partial file or spool folder is left."""


def _raise_terminated(signum: int, frame: object) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second SIGTERM must not break off the clean-up
    raise Terminated


@contextmanager
def sigterm_unwinds() -> Iterator[None]:
    """While inside, SIGTERM raises Terminated in the main thread (elsewhere nothing changes)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, before)


def check_common_options(args: argparse.Namespace) -> None:
    """UnlocError naming the option and its rule for a common option out of range (NaN and infinities
    included: they pass argparse's float)."""
    from unloc_stream.datasets.base import check_seconds
    from unloc_stream.errors import UnlocError

    requested_jobs = getattr(args, "jobs", None)
    if requested_jobs is not None and requested_jobs < 0:
        raise UnlocError(f"--jobs {requested_jobs}: must be 0 (decode in the writing process) or more")
    if args.duration is not None:
        check_seconds("--duration", args.duration, "a finite number of seconds > 0", args.duration > 0)
    check_seconds("--start", args.start, "a finite number of seconds, 0 or more", args.start >= 0)
    check_seconds("--max-gap", args.max_gap, "a finite number of seconds, 0 (no limit) or more",
                  args.max_gap >= 0)
    if args.chunk_size < 1:
        raise UnlocError(f"--chunk-size {args.chunk_size}: must be at least 1 byte")


def check_times(listing: Listing, dataset: str) -> None:
    """UnlocError when a frame or message lies outside the times a conversion can write (0..2^63-1 ns);
    the datasets check their own tables, this catches the rest before anything is written."""
    from unloc_stream.datasets.base import time_in_range
    from unloc_stream.errors import UnlocError

    frames, messages = listing.frames, listing.messages  # both in time order
    for frame in (frames[0], frames[-1]) if frames else ():
        if not time_in_range(frame.timestamp_ns):
            raise UnlocError(f"{frame.path}: its time {frame.timestamp_ns} ns is outside the times a "
                             "conversion can write (0..2^63-1 ns)")
    for m in (messages[0], messages[-1]) if messages else ():
        if not time_in_range(m.log_time_ns):
            raise UnlocError(f"{dataset}: a {m.topic} row at {m.log_time_ns} ns is outside the times a "
                             "conversion can write (0..2^63-1 ns)")


def run(args: argparse.Namespace) -> int:
    """Convert args.src with the chosen dataset's converter and print the summary; SIGTERM stops it as
    Ctrl-C does (exit 143), leaving nothing behind."""
    try:
        with sigterm_unwinds():
            return _run(args)
    except Terminated:
        print("unloc convert: terminated", file=sys.stderr)
        return 143


def _run(args: argparse.Namespace) -> int:
    from unloc_stream.datasets import get_dataset, heap
    from unloc_stream.datasets.base import Attachment, ConvertOptions, check_frame_files, source_path
    from unloc_stream.datasets.pipeline import convert_listing
    from unloc_stream.errors import UnlocError
    from unloc_stream.mcap.writer import DEFAULT_ZSTD_LEVEL, check_new_mcap, check_zstd_option

    check_new_mcap(args.output, args.force)
    check_common_options(args)
    requested_jobs = getattr(args, "jobs", None)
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
    listed = len(listing.frames)
    check_frame_files(listing, args.src, bool(getattr(args, "follow_links", False)), args.skip_bad)
    if listed and not listing.frames:
        raise UnlocError(f"{args.src}: none of its {listed} frames is a file to convert (the first: "
                         f"{listing.skipped[-listed]})")
    check_times(listing, args.dataset)
    # Always one attachment: what was converted and how (no wall-clock time, so the bytes stay the same).
    facts = {
        "dataset": args.dataset,
        "source": source_path(args.src).name,
        "sensors": list(sensors or []),
        "start_s": args.start,
        "duration_s": args.duration,
        "skip_bad": args.skip_bad,
        "max_gap_s": args.max_gap,
        "ground_truth": listing.trajectory.source if listing.trajectory else None,
        "options": recorded_options(vars(args), cls),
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
