"""Record what arrives on Zenoh under the prefix to MCAP: payload bytes and times unchanged, with schemas.

The file is written as OUT.mcap.partial and flushed every second, so a crash leaves it readable up to
its last second; SIGINT, SIGTERM or SIGHUP finishes it and renames it to OUT.mcap. Messages its publishers
sent that never arrived (gaps in the count of each attachment) are reported per topic, in the summary
and in the file's unloc.record.loss metadata.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from unloc_stream.cli.arguments import (
    add_compression_arguments,
    add_list_argument,
    add_quiet_argument,
    settings_from_file_or_args,
)
from unloc_stream.live.config import add_zenoh_arguments

EXAMPLES = """examples:
  unloc record poses.mcap
  unloc record out.mcap --topics /unloc/estimate/worker,/unloc/pose/worker,/ground_truth/radar
  unloc record out.mcap --duration 30 --mode client --connect tcp/127.0.0.1:7447
  unloc record out.mcap --compression none     # the least CPU; --zstd-level 3 for smaller files
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `unloc record`."""
    parser.add_argument("out", type=Path, nargs="?", metavar="OUT.mcap", help="the MCAP file to write")
    parser.add_argument("--settings", type=Path, default=None, metavar="FILE.json",
                        help="take the recording's settings from this file (RecordSettings.to_json, as "
                             "`unloc pipeline` gives its recorder) instead of OUT.mcap and the options below")
    add_list_argument(parser, "--topics", "TOPIC,...",
                      "topics to keep, comma-separated (default: everything under the prefix)")
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    parser.add_argument("--force", action="store_true",
                        help="replace OUT.mcap, or the OUT.mcap.partial of a recording that did not finish")
    add_compression_arguments(parser)
    parser.add_argument("--idle-priority", action="store_true",
                        help="write from a thread at idle CPU priority, so that the live path's threads "
                             "take a core first on a quiet host (it hands over to normal priority once 150 "
                             "messages wait); not on a busy host, where it falls seconds behind")
    parser.add_argument("--max-queue-mb", type=float, default=None, metavar="MB",
                        help="received bytes that may wait to be written before further samples are dropped "
                             "(counted per topic in the summary and the file); default 1024, about 30 s of "
                             "six sensor streams")
    parser.add_argument("--name", default="recorder", help="name of this recorder (its liveliness token)")
    parser.add_argument("--summary-json", default=None, metavar="PATH", help="write the final figures here")
    add_quiet_argument(parser, "no summary on stdout")
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Record until interrupted (or --duration), then finish the file."""
    from unloc_stream.live.config import options_from_args, session_scope
    from unloc_stream.live.record_settings import RecordSettings
    from unloc_stream.live.recorder import DEFAULT_MAX_QUEUE_MB, Recorder
    from unloc_stream.live.signals import stop_on_signals, write_summary
    from unloc_stream.live.summaries import record_text
    from unloc_stream.mcap.writer import check_new_mcap

    s = settings_from_file_or_args(RecordSettings, args, "OUT.mcap", args.out)
    out = check_new_mcap(s.out, s.force)
    queue_mb = DEFAULT_MAX_QUEUE_MB if s.max_queue_mb is None else s.max_queue_mb
    opts = options_from_args(args)
    with stop_on_signals() as stop, session_scope(opts) as session:
        rec = Recorder(session, opts.prefix, out, topics=list(s.topics) if s.topics else None, name=s.name,
                       progress=not args.quiet, compression=s.compression, zstd_level=s.zstd_level,
                       yield_cpu=s.idle_priority, max_queue_mb=queue_mb)
        stats = rec.run(stop, duration_s=s.duration)
    summary = stats.as_dict()
    write_summary(args.summary_json, summary)
    if not args.quiet:
        print(record_text(summary, str(out)))
        print(json.dumps({"record": summary}))
    return 0
