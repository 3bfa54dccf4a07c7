"""Replay + worker + recorder as three processes on one embedded peer network, then a summary.

The recorder listens on a free loopback port, the worker and the replay connect to it (and listen on
ephemeral loopback ports, so gossip joins them directly). The replay starts once the recorder and the
worker hold their liveliness tokens; after it ends and a drain, the worker and then the recorder are
stopped with SIGINT, and the summary (frames, poses, drops, latency) is printed. POSES.mcap holds the
replayed channels plus the worker's estimates, so `unloc score` can compare them with the ground truth.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from unloc_stream.cli.arguments import (
    add_compression_arguments,
    add_fusion_argument,
    add_quiet_argument,
    add_refine_argument,
    add_replay_arguments,
    settings_from_args,
)
from unloc_stream.errors import InputError, UnlocError
from unloc_stream.live.record_settings import RecordSettings
from unloc_stream.live.replay import ReplaySettings
from unloc_stream.live.worker_settings import WorkerSettings

EXAMPLES = """examples:
  unloc pipeline test.mcap --model model.pt -o poses.mcap
  unloc pipeline test.mcap --model model.pt -o poses.mcap --sensors L1,R --fast
  unloc pipeline test.mcap --model model.pt -o poses.mcap --rate 0.5 --summary-json summary.json
  unloc pipeline test.mcap --model model.pt -o poses.mcap --preload   # the replay publishes from memory
  unloc pipeline test.mcap --model model.pt -o poses.mcap --compression none   # the least CPU
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `unloc pipeline`."""
    parser.add_argument("file", type=Path, metavar="FILE.mcap", help="the MCAP file to replay")
    parser.add_argument("--model", required=True, type=Path, metavar="CKPT", help="the UnLoc checkpoint")
    parser.add_argument("-o", "--output", required=True, type=Path, metavar="POSES.mcap",
                        help="the recording: replayed channels plus the estimates")
    parser.add_argument("--sensors", default=None, help="sensors the worker uses (default: the model's)")
    parser.add_argument("--pace", default=None, help="the worker's pacing sensor")
    parser.add_argument("--max-age", default=None, type=float, metavar="S", help="the worker's --max-age")
    parser.add_argument("--name", default="worker", help="the worker's name")
    add_fusion_argument(parser)
    add_refine_argument(parser)
    add_replay_arguments(parser.add_argument_group("the replay (unloc replay's options)"), "replay")
    parser.add_argument("--drain", type=float, default=2.0, metavar="S",
                        help="seconds to wait after the replay before stopping worker and recorder")
    parser.add_argument("--startup-timeout", type=float, default=120.0, metavar="S",
                        help="how long the worker (model loading) and the recorder may take to come up")
    parser.add_argument("--prefix", default="unloc/car", help="key prefix of the pipeline's network")
    parser.add_argument("--no-shm", dest="shm", action="store_false",
                        help="all three processes send without Zenoh's shared memory (through the socket)")
    parser.add_argument("--summary-json", default=None, metavar="PATH", help="write the summary here")
    add_quiet_argument(parser, "no status lines on stderr and no summary on stdout (use --summary-json)")
    parser.add_argument("--force", action="store_true", help="replace an existing -o POSES.mcap")
    parser.add_argument("--idle-priority", action="store_true",
                        help="the recorder writes at idle CPU priority (unloc record --idle-priority)")
    add_compression_arguments(parser.add_argument_group("the recording (unloc record's options)"))


def _check_replayable(settings: ReplaySettings) -> list[str]:
    """The replay's own checks of its file (an MCAP file, sensor topics among the chosen ones), made
    before any process starts, so a bad input is one line and leaves no output; the topics it will send."""
    from unloc_stream.live.replay import choose_topics, open_replayable

    with open_replayable(settings.file) as reader:
        return choose_topics(settings.file, list(reader.topics()), list(settings.topics or []) or None)


def _check_worker(settings: WorkerSettings) -> tuple[str, ...]:
    """The worker's own checks of its checkpoint, made before any process starts; the sensors it will use
    (--sensors, else those the model was trained for)."""
    from unloc_stream.rig import load_checkpoint

    if not settings.model.is_file():
        raise InputError(f"{settings.model}: no such checkpoint")
    try:
        model = load_checkpoint(settings.model).sensor_set
    except ValueError as exc:
        raise UnlocError(str(exc)) from None
    settings.check_trained_for(model)
    sensors, _ = settings.chosen(model)
    return sensors or model.names


def _check_sensors_meet(path: Path, topics: list[str], used: tuple[str, ...], chosen: bool) -> None:
    """UnlocError when the replay would send no frame of a sensor the worker uses: no pose could come."""
    from unloc_stream.live.replay import sensor_topics

    known = sensor_topics(path)
    sent = [known[t] for t in topics if t in known]
    if not set(sent) & set(used):
        whose = "chosen by --sensors" if chosen else "those the model was trained for"
        raise UnlocError(f"{path}: none of the sensors it sends ({', '.join(sent)}) is one the worker uses "
                         f"({', '.join(used)}: {whose}), so no pose could be published")


def run(args: argparse.Namespace) -> int:
    """Run the three processes; exit 0 only when all three finished cleanly."""
    import json

    from unloc_stream.live.config import check_prefix
    from unloc_stream.live.pipeline import PipelineSpec, run_pipeline
    from unloc_stream.live.signals import write_summary
    from unloc_stream.live.summaries import pipeline_text
    from unloc_stream.mcap.writer import check_new_mcap

    if not args.file.is_file():
        raise InputError(f"{args.file}: no such file")
    check_prefix(args.prefix)
    out = check_new_mcap(args.output, args.force)
    replay = settings_from_args(ReplaySettings, args)
    topics = _check_replayable(replay)
    worker = settings_from_args(WorkerSettings, args, rig=args.file)  # the worker runs with the drive's rig
    _check_sensors_meet(args.file, topics, _check_worker(worker), bool(args.sensors))
    spec = PipelineSpec(replay=replay, worker=worker, output=out, drain_s=args.drain,
                        startup_timeout_s=args.startup_timeout, prefix=args.prefix.strip("/"),
                        record=RecordSettings(out, compression=args.compression, zstd_level=args.zstd_level,
                                              idle_priority=args.idle_priority),
                        shm=args.shm, quiet=args.quiet)
    summary = run_pipeline(spec)
    failed = [name for name, rc in summary["exit_codes"].items() if rc != 0]
    if failed:  # its figures would be partial; the run left no output
        codes = ", ".join(f"{name} {rc}" for name, rc in summary["exit_codes"].items())
        raise UnlocError(f"pipeline: {', '.join(failed)} failed (exit codes: {codes}; the error is above); "
                         f"no output written")
    write_summary(args.summary_json, summary)
    if not args.quiet:
        print(pipeline_text(summary))
        print(json.dumps({"pipeline": summary}))
    return 0
