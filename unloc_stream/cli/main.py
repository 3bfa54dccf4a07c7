"""The `unloc` command line: one module per subcommand, imported only when that subcommand runs."""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from unloc_stream.device import DEVICE_HELP
from unloc_stream.errors import (
    ConfigError,
    FormatError,
    InputError,
    NetworkError,
    OutputError,
    UnlocError,
)

# name -> (module, what it takes, one-line help). Each module defines `add_arguments(parser)` and
# `run(args) -> int`; the top-level help lists each command as "TAKES — HELP".
EXIT_CODES: dict[type[UnlocError], int] = {
    ConfigError: 2,
    InputError: 2,
    FormatError: 2,
    OutputError: 2,
    NetworkError: 2,
    UnlocError: 2,
}
"""The exit code of each kind of error (the most specific class listed wins); every one is 2 today, as
for a usage error, so that scripts written against earlier versions keep working."""

__all__ = ["COMMANDS", "DEVICE_HELP", "EXIT_CODES", "build_parser", "exit_code", "main"]

COMMANDS: dict[str, tuple[str, str, str]] = {
    "info": ("unloc_stream.cli.info", "FILE.mcap",
             "describe the file: channels, rates, times, metadata, damage"),
    "convert": ("unloc_stream.cli.convert", "oxford|apollo|kitti|pcd|rosbag SRC -o OUT.mcap",
                "convert one dataset folder (or ROS bag) to one MCAP file"),
    "export": ("unloc_stream.cli.export", "ros2 FILE.mcap -o OUT/",
               "write the file as a ROS 2 bag (rosbag2 folder, MCAP storage, CDR)"),
    "model": ("unloc_stream.cli.model", "[--preset paper|small | --checkpoint CKPT]",
              "print the network's stage shapes and parameter counts"),
    "train": ("unloc_stream.cli.train", "FILE.mcap... -o CKPT",
              "train UnLoc on the common-ground-truth samples of one or more MCAP files"),
    "score": ("unloc_stream.cli.score", "FILE.mcap... [--model CKPT] [-o SCORED.mcap] [--report DIR]",
              "localize every sample of the file in batch (or score the estimates recorded in it); "
              "poses and a report"),
    "replay": ("unloc_stream.cli.replay", "FILE.mcap",
               "publish the file's channels over Zenoh at their recorded pace"),
    "localize": ("unloc_stream.cli.localize", "--model CKPT",
                 "live worker: localize from the sensors on Zenoh, publish poses"),
    "record": ("unloc_stream.cli.record", "OUT.mcap",
               "record Zenoh traffic to one MCAP file, bytes and times unchanged"),
    "pipeline": ("unloc_stream.cli.pipeline", "FILE.mcap --model CKPT -o POSES.mcap",
                 "replay, worker and recorder as three processes; a summary"),
    "sensors": ("unloc_stream.cli.sensors", "[--name NAME] [--set L1,C1,R | --status]",
                "get or set a running worker's sensors, or read its status"),
    "view": ("unloc_stream.cli.view", "",
             "serve the live system to the Foxglove app over WebSocket"),
}

EPILOG = """examples:
  unloc convert oxford ~/data/2019-01-10-14-36-48-radar-oxford-10k -o drive.mcap
  unloc info drive.mcap
  unloc train train.mcap -o model.pt --preset small --epochs 20
  unloc score test.mcap --model model.pt -o scored.mcap --report report/ --ablation
  unloc pipeline test.mcap --model model.pt -o poses.mcap
  unloc <command> --help   (every command lists its own examples)
"""


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions and examples as written; "(default: X)" after an option's help where X tells something."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if (
            "default" in text.lower()  # the help says it in words
            or default is None
            or default is argparse.SUPPRESS
            or isinstance(default, bool)  # flags
            or default in ("", [], ())
            or not (action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE))
        ):
            return action.help
        return f"{text} (default: %(default)s)"


def version() -> str:
    """The installed distribution's version (pyproject.toml's), or "unknown" when run from a bare checkout."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("unloc")
    except PackageNotFoundError:
        return "unknown"


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every subcommand whose module is present."""
    parser = argparse.ArgumentParser(
        prog="unloc",
        description="Sensor logs to MCAP, UnLoc localization (live over Zenoh or batch), poses back to MCAP.",
        epilog=EPILOG,
        formatter_class=_Formatter,
    )
    parser.add_argument("--version", action="version", version=f"unloc {version()}")
    limits = parser.add_argument_group(
        "input limits (before the command; a file or peer declaring more is refused before anything is "
        "allocated; the variables in brackets do the same, and child processes inherit them)")
    limits.add_argument("--max-record-mb", type=float, default=None, metavar="MB",
                        help="largest MCAP record, decompressed chunk, message or network payload "
                             "(default 256; UNLOC_MAX_RECORD_MB)")
    limits.add_argument("--max-image-mpix", type=float, default=None, metavar="MPIX",
                        help="largest decoded image in megapixels (default 64; UNLOC_MAX_IMAGE_MPIX)")
    limits.add_argument("--max-points", type=float, default=None, metavar="N",
                        help="most points of one point cloud file (default 16e6; UNLOC_MAX_POINTS)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, takes, what) in COMMANDS.items():
        help_text = f"{takes} — {what}" if takes else what
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name == module_name:
                continue
            raise
        doc = (module.__doc__ or what).strip()
        cmd = sub.add_parser(
            name, help=help_text, description=doc, epilog=getattr(module, "EXAMPLES", None),
            formatter_class=_Formatter,
            allow_abbrev=False,  # `--mode` must not pass for `--model`, nor any prefix for another option
        )
        module.add_arguments(cmd)
        cmd.set_defaults(_run=module.run, _parser=cmd)
    return parser


def exit_code(exc: UnlocError) -> int:
    """The exit code of an error: that of its nearest class in EXIT_CODES."""
    for kind in type(exc).__mro__:
        if kind in EXIT_CODES:
            return EXIT_CODES[kind]
    return 2


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    if os.environ.get("UNLOC_PARENT_PID"):  # a child of `unloc pipeline`: it ends with its parent
        from unloc_stream.live.signals import die_with_parent

        die_with_parent()
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    command_parser = vars(args).pop("_parser", None)
    if extra:  # said by the command's parser, with its usage, not the top-level one's
        (command_parser or parser).error(f"unrecognized arguments: {' '.join(extra)}")
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        from unloc_stream.limits import set_from_options

        set_from_options(args.max_record_mb, args.max_image_mpix, args.max_points)
        return int(args._run(args) or 0)
    except UnlocError as exc:
        print(f"unloc {args.command}: error: {exc}", file=sys.stderr)
        return exit_code(exc)
    except KeyboardInterrupt:
        print("unloc: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader of our output went away (`unloc info X | head`): stop quietly, as a shell tool does.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as exc:  # a file the command could not write or read (a full disk, a name too long)
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"unloc {args.command}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
