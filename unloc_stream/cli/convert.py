"""Convert a raw dataset folder (Oxford Radar RobotCar, Apollo-SouthBay, KITTI odometry, a PCD folder) or a
ROS bag into one MCAP file with every sensor, the calibration on /tf_static and the common ground truth (a
pose per sensor frame on /ground_truth/<sensor> and the sample groups on /unloc/samples). Frames are decoded
in parallel worker processes; the same input gives a byte-identical file."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import fields
from pathlib import Path

from unloc_stream.cli.arguments import add_quiet_argument, settings_from_args
from unloc_stream.datasets.convert import ConvertSettings, default_jobs

EXAMPLES = """examples:
  unloc convert oxford ~/data/2019-01-10-14-36-48-radar-oxford-10k -o drive.mcap
  unloc convert oxford SEQ -o part.mcap --sensors radar,L1,C1 --start 60 --duration 30 --radar-cartesian
  unloc convert kitti ~/kitti/dataset/sequences/00 --poses ~/kitti/dataset/poses/00.txt -o kitti00.mcap
  unloc convert pcd ~/perth/scans --poses poses.txt --pose-format tum -o perth.mcap --skip-bad
  unloc convert apollo ~/apollo/SunnyvaleBigloop/2018-10-03 -o apollo.mcap --compression zstd  # smallest
  unloc convert rosbag drive.bag -o drive.mcap --map L1=/points_raw,C1=/image_raw,poses=/odom
"""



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
        default=ConvertSettings.start,
        metavar="S",
        help="skip the first S seconds (from the first frame of the selected sensors)",
    )
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="convert only S seconds")
    parser.add_argument(
        "--skip-bad",
        action="store_true",
        help="skip bad frames or rows (counted in the end summary) instead of stopping",
    )
    _add_file_arguments(parser)
    add_quiet_argument(parser, "no summary on stderr")
    for cls in datasets.values():
        cls.add_arguments(parser)



def _add_file_arguments(parser: argparse.ArgumentParser) -> None:
    """Decoder processes and the MCAP file's compression, chunking and sample pairing."""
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
        default=ConvertSettings.compression,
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
        default=ConvertSettings.chunk_size,
        metavar="BYTES",
        help="MCAP chunk size (chunks close on size only, for byte-identical output)",
    )
    parser.add_argument(
        "--max-gap",
        type=float,
        default=ConvertSettings.max_gap,
        metavar="S",
        help="a sample pairs frames at most S seconds from the anchor frame (0: no limit)",
    )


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


def own_settings(dataset: str, args: argparse.Namespace) -> object:
    """The chosen dataset's own settings from the options given (they default to argparse.SUPPRESS, so
    only given ones are in `args`); ConfigError for an option of another dataset."""
    from unloc_stream.datasets import get_dataset, registry
    from unloc_stream.errors import ConfigError

    kind = get_dataset(dataset).settings_type
    mine = {f.name for f in fields(kind)}
    for name, cls in registry().items():
        foreign = sorted({f.name for f in fields(cls.settings_type)} - mine & set(vars(args)))
        if foreign:
            flag = "--" + foreign[0].replace("_", "-")
            raise ConfigError(f"{flag} is an option of {name}, not of {dataset}")
    return settings_from_args(kind, args)


def run(args: argparse.Namespace) -> int:
    """Convert args.src with the chosen dataset's converter and print the summary; SIGTERM stops it as
    Ctrl-C does (exit 143), leaving nothing behind."""
    from unloc_stream.datasets.convert import convert

    try:
        with sigterm_unwinds():
            convert(args.dataset, args.src, args.output, settings_from_args(ConvertSettings, args),
                    own_settings(args.dataset, args))
            return 0
    except Terminated:
        print("unloc convert: terminated", file=sys.stderr)
        return 143
