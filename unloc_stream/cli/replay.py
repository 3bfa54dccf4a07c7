"""Publish an MCAP file's channels over Zenoh at their recorded pace (or flat out).

Every chosen channel goes through its own publisher (congestion control BLOCK) with a liveliness token;
the payload is the message's bytes, the msgpack attachment its log_time, publish_time and sequence, and
the schemas are served on <prefix>/_schema/** so a subscriber decodes without the file.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from unloc_stream.cli.arguments import (
    add_list_argument,
    add_quiet_argument,
    add_replay_arguments,
    add_ros2_arguments,
    settings_from_file_or_args,
)
from unloc_stream.errors import InputError
from unloc_stream.live.config import add_zenoh_arguments

EXAMPLES = """examples:
  unloc replay drive.mcap
  unloc replay drive.mcap --fast --topics /velodyne_left,/radar,/ground_truth/radar
  unloc replay drive.mcap --rate 0.5 --loop --prefix unloc/car2
  unloc replay drive.mcap --preload --loop      # read into memory first: no file reading while publishing
  unloc replay drive.mcap --mode client --connect tcp/192.168.1.10:7447
  unloc replay drive.mcap --no-shm       # large frames through the socket, not shared memory
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `unloc replay`."""
    parser.add_argument("file", type=Path, nargs="?", metavar="FILE.mcap", help="the MCAP file to replay")
    add_replay_arguments(parser)
    parser.add_argument("--loop", action="store_true", help="start again at the end, until interrupted")
    parser.add_argument("--settings", type=Path, default=None, metavar="FILE.json",
                        help="take the replay's settings from this file (ReplaySettings.to_json, as "
                             "`unloc pipeline` gives its replay) instead of FILE.mcap and the options above")
    parser.add_argument("--wait-subscribers", type=float, default=2.0, metavar="S",
                        help="wait up to S seconds for a subscriber on every topic before starting")
    add_list_argument(parser, "--wait-for", "KEY,...",
                      "liveliness keys (e.g. PREFIX/worker/NAME), comma-separated, to see before starting")
    add_ros2_arguments(parser, "the frames, poses and transforms (the types of `unloc export ros2`)")
    parser.add_argument("--summary-json", default=None, metavar="PATH", help="write the final figures here")
    add_quiet_argument(parser, "no summary on stdout")
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Replay the file; exit 0 when it was sent completely (or interrupted by a signal)."""
    from unloc_stream.live.config import options_from_args, session_scope
    from unloc_stream.live.replay import SHM_LINGER_S, ReplaySettings, replay
    from unloc_stream.live.signals import stop_on_signals, write_summary
    from unloc_stream.live.summaries import replay_text

    settings = settings_from_file_or_args(ReplaySettings, args, "FILE.mcap", args.file)
    if not settings.file.is_file():
        raise InputError(f"{settings.file}: no such file")
    opts = options_from_args(args)
    with stop_on_signals() as stop, session_scope(opts) as session:
        stats = replay(session, settings, opts.prefix, stop=stop, progress=not args.quiet,
                       linger_s=SHM_LINGER_S if opts.shm else 0.0)
    summary = stats.as_dict()
    write_summary(args.summary_json, summary)
    if not args.quiet:
        print(replay_text(summary, str(settings.file)))
        print(json.dumps({"replay": summary}))
    return 0
