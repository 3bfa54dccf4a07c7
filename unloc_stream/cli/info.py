"""Describe an MCAP file: every channel with its schema, encoding, message count, rate, first and last time
and bytes; totals; metadata and attachments. The whole file is read and checked (chunk CRCs, record
layout, summary). For a damaged file (truncated, CRC mismatch, never finished, empty, not MCAP) it prints
what could be read, then one line naming the file and the byte offset of the damage, and exits 2."""

from __future__ import annotations

import argparse
import json
import sys

from unloc_stream.cli.arguments import add_quiet_argument
from unloc_stream.errors import UnlocError
from unloc_stream.mcap.info import format_report, report_dict

EXAMPLES = """examples:
  unloc info drive.mcap
  unloc info drive.mcap --json > drive-info.json
  unloc info recording.mcap.partial      (a killed recording: what was flushed, then the damage)
"""

PROGRESS_MIN_BYTES = 64 * 1024 * 1024


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `unloc info`."""
    parser.add_argument("file", help="the MCAP file")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of tables")
    add_quiet_argument(parser)


def run(args: argparse.Namespace) -> int:
    """Scan the file, print the report, and raise UnlocError (exit 2) when it is damaged."""
    from unloc_stream.mcap.reader import McapReader
    from unloc_stream.progress import Progress

    with McapReader(args.file, tolerate_damage=True) as reader:
        show = not args.quiet and reader.size >= PROGRESS_MIN_BYTES
        progress = Progress(f"scanning {args.file}", unit="chunks", enabled=show)
        report = reader.scan(progress=progress)
        if show:
            progress.close()
    d = report_dict(report)
    if args.json:
        json.dump(d, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(format_report(d))
    sys.stdout.flush()
    if report.damage:
        raise UnlocError(report.damage)
    return 0
