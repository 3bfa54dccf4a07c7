"""Options shared by several commands, and the one mapping of parsed arguments onto a settings dataclass."""

from __future__ import annotations

import argparse
from dataclasses import fields
from typing import Any, TypeVar

from unloc_stream.device import DEVICE_HELP

T = TypeVar("T")


def settings_from_args(cls: type[T], args: argparse.Namespace, **given: Any) -> T:
    """`cls` built from the arguments named as its fields (and `given`); the settings check themselves."""
    names = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    values = {k: v for k, v in vars(args).items() if k in names}
    return cls(**{**values, **given})


def settings_from_file_or_args(cls: type[T], args: argparse.Namespace, needed: str, given: object) -> T:
    """A child's settings: from `--settings FILE.json` (`cls.from_json`) when given, else from the
    arguments; ConfigError when neither names what it needs (`needed`, e.g. "OUT.mcap")."""
    from unloc_stream.errors import ConfigError

    if args.settings is not None:
        return cls.from_json(args.settings)  # type: ignore[attr-defined,no-any-return]
    if given is None:
        raise ConfigError(f"give {needed} (or --settings FILE.json)")
    return settings_from_args(cls, args)


def add_fusion_argument(parser: argparse.ArgumentParser) -> None:
    """--fusion, the same for every command that fuses several sensors' poses (unloc_core.fusion)."""
    # unloc_core.fusion.FUSION_MODES, not imported here: it loads numpy and scipy for every command.
    parser.add_argument("--fusion", choices=("auto", "mean", "weighted"), default="auto",
                        help="how the sensors' poses become one: weighted by each sensor's held-out error "
                             "stored in the checkpoint (inverse variance), mean (equal weights), "
                             "or auto (weighted when the checkpoint has the errors)")


def add_device_argument(parser: argparse.ArgumentParser) -> None:
    """--device, with the same default (auto) for every command that runs the network."""
    parser.add_argument("--device", default="auto", help=DEVICE_HELP)


def add_quiet_argument(parser: argparse.ArgumentParser, also: str = "") -> None:
    """-q/--quiet, the same flag on every command that prints progress; `also` says what else it keeps
    off stdout (a summary), beside the progress line on stderr."""
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="no progress line on stderr" + (f"; {also}" if also else ""))


def add_ros2_arguments(parser: argparse.ArgumentParser, what: str) -> None:
    """--ros2 and --domain, the same for every command that can also speak to ROS 2 nodes (rmw_zenoh);
    the settings (WorkerSettings, ReplaySettings) check them and resolve the domain."""
    parser.add_argument("--ros2", action="store_true",
                        help=f"also publish {what} for ROS 2 nodes on rmw_zenoh's keys (CDR, its "
                             f"attachment and liveliness tokens): `ros2 topic echo` with "
                             f"RMW_IMPLEMENTATION=rmw_zenoh_cpp on the same Zenoh network reads them")
    parser.add_argument("--domain", type=int, default=None, metavar="N",
                        help="the ROS domain id of --ros2 (default: $ROS_DOMAIN_ID, else 0)")


def comma_list(text: str) -> list[str]:
    """The values of a list option given as one comma-separated word (`--topics /radar,/velodyne_left`),
    so that it never takes a positional argument that follows; empty items are dropped."""
    items = [s.strip() for s in text.split(",") if s.strip()]
    if not items:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {text!r}")
    return items


def add_list_argument(parser: argparse.ArgumentParser, flag: str, metavar: str, help: str) -> None:
    """A list option as a comma list; given twice, the lists add up."""
    parser.add_argument(flag, type=comma_list, action="extend", default=None, metavar=metavar, help=help)


def add_refine_argument(parser: argparse.ArgumentParser) -> None:
    """--refine, the same for every command that localizes (unloc_core.localizer.REFINE_MODES)."""
    parser.add_argument(
        "--refine",
        choices=("auto", "none", "retrieval", "retrieval-turned"),
        default="auto",
        help="each sensor's pose: none = the paper's regression; retrieval = from the nearest training "
        "frames by the network's own features (the checkpoint's place map); retrieval-turned = the same, "
        "LiDAR and radar frames also compared turned 180° (streets driven the other way); auto (default): "
        "retrieval when the checkpoint has a map",
    )


def add_replay_arguments(parser: argparse.ArgumentParser, what: str = "publish") -> None:
    """--rate/--fast, --topics and --preload of a replay (`unloc replay`, and `unloc pipeline`'s replay);
    the defaults are ReplaySettings'."""
    from unloc_stream.live.replay import ReplaySettings

    pace = parser.add_mutually_exclusive_group()
    pace.add_argument("--rate", type=float, default=ReplaySettings.rate,
                      help="speed factor against the recorded pace")
    pace.add_argument("--fast", action="store_true", help="publish flat out, ignoring the recorded pace")
    add_list_argument(parser, "--topics", "TOPIC,...",
                      f"topics to {what}, comma-separated (default: every channel)")
    parser.add_argument("--preload", action="store_true",
                        help="read the chosen channels into memory before publishing, so that no file "
                             "reading runs beside the transport (lower latency for the subscribers, as "
                             "with live sensors); at most half the available memory")


def add_compression_arguments(parser: argparse.ArgumentParser) -> None:
    """--compression and --zstd-level of a recording (`unloc record`, and `unloc pipeline`'s recorder)."""
    parser.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd",
                        help="chunk compression of the recording")
    parser.add_argument("--zstd-level", type=int, default=None, metavar="N",
                        help="zstd's level (default 1: 2-3x as fast as level 3 for files about 5%% larger, "
                             "so that the recorder keeps up; higher is smaller and slower, negative faster)")
