"""Live localization worker: subscribes to every sensor key on Zenoh and localizes with the sensors selected.

It predicts when a new frame of the pacing sensor arrives (--pace, default the fastest selected sensor),
with the newest fresh frame of every other selected sensor, and publishes a foxglove.PoseInFrame on
<prefix>/unloc/pose/<name> and an unloc.PoseEstimate on <prefix>/unloc/estimate/<name>, plus its
unloc.WorkerStatus every second. Queryables: <prefix>/worker/<name>/sensors (get or set the selection)
and <prefix>/worker/<name>/status. A sensor that dies is left out within a second and taken back when
it returns; malformed payloads are counted and skipped.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from unloc_stream.cli import (
    add_device_argument,
    add_fusion_argument,
    add_quiet_argument,
    add_refine_argument,
    add_ros2_arguments,
    check_device,
    ros2_domain_of,
)
from unloc_stream.errors import UnlocError
from unloc_stream.zenoh_config import add_zenoh_arguments

EXAMPLES = """examples:
  unloc localize --model model.pt
  unloc localize --model model.pt --sensors L1,C1,R --name car1
  unloc localize --model model.pt --sensors R --pace radar --max-age 0.5
  unloc localize --model model.pt --fusion mean      # equal weights instead of the held-out ones
  unloc localize --model model.pt --mode client --connect tcp/127.0.0.1:7447
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `unloc localize`."""
    parser.add_argument("--model", required=True, type=Path, metavar="CKPT", help="the UnLoc checkpoint")
    parser.add_argument("--sensors", default=None,
                        help="sensors to use: names or short names, comma-separated (default: the model's)")
    parser.add_argument("--name", default="worker", help="worker name (its topics and queryables)")
    parser.add_argument("--pace", default=None, help="pacing sensor (default: fastest selected alive)")
    parser.add_argument("--max-age", type=float, default=None, metavar="S",
                        help="max age of a sensor's newest frame (default: 5 periods at the sensor's rate, "
                             "within 0.3-0.8 s)")
    add_device_argument(parser)
    parser.add_argument("--threads", type=int, default=max(1, (os.cpu_count() or 2) // 2),
                        help="torch CPU threads (few threads keep the latency of one prediction low)")
    add_fusion_argument(parser)
    add_refine_argument(parser)
    add_ros2_arguments(parser, "the estimates (geometry_msgs/msg/PoseWithCovarianceStamped on --ros2-topic)")
    parser.add_argument("--ros2-topic", default="/unloc/pose", help="the ROS 2 topic of --ros2")
    parser.add_argument("--summary-json", default=None, metavar="PATH", help="write the final status here")
    add_quiet_argument(parser, "no ready line on stderr and no final status on stdout (warnings stay)")
    add_zenoh_arguments(parser)


def check_name(name: str) -> str:
    """A worker name is one key chunk: no '/', no wildcards."""
    if not name or any(ch in name for ch in "/*$?#"):
        raise UnlocError(f"--name {name!r}: must be one key chunk without / * $ ? #")
    return name


def check_worker_arguments(args: argparse.Namespace) -> tuple[tuple[str, ...] | None, str | None]:
    """--name, --model, --sensors, --pace and --max-age of a worker (`localize`, and `pipeline` before it
    starts one); the sensors and the pacing sensor by their full names."""
    from unloc_core.sensors import resolve_sensor, resolve_sensors

    check_name(args.name)
    if not args.model.is_file():
        raise UnlocError(f"{args.model}: no such checkpoint")
    try:
        sensors = resolve_sensors(args.sensors) if args.sensors else None
        pace = resolve_sensor(args.pace) if args.pace else None
    except ValueError as exc:
        raise UnlocError(f"--sensors/--pace: {exc}") from None
    if pace and sensors and pace not in sensors:
        raise UnlocError(f"--pace {args.pace}: not among --sensors {args.sensors}")
    if args.max_age is not None and args.max_age <= 0:
        raise UnlocError(f"--max-age {args.max_age}: must be > 0")
    return (tuple(sensors) if sensors else None), pace


def check_trained_for(args: argparse.Namespace, known: tuple[str, ...], sensors: tuple[str, ...] | None,
                      pace: str | None) -> None:
    """UnlocError when --sensors or --pace names a sensor the checkpoint was not trained for."""
    unknown = [s for s in (sensors or ()) if s not in known]
    if unknown:
        raise UnlocError(f"--sensors: {args.model} was not trained for {', '.join(unknown)} "
                         f"(it knows {', '.join(known)})")
    if pace and pace not in known:
        raise UnlocError(f"--pace {args.pace}: {args.model} was not trained for it "
                         f"(it knows {', '.join(known)})")


def run(args: argparse.Namespace) -> int:
    """Serve until SIGINT/SIGTERM; print the final status."""
    from unloc_stream.live_signals import stop_on_signals, write_summary
    from unloc_stream.live_summaries import worker_text
    from unloc_stream.worker import Predictor, Worker, WorkerOptions
    from unloc_stream.zenoh_config import options_from_args, session_scope

    name = args.name
    sensors, pace = check_worker_arguments(args)
    check_device(args.device)
    if args.threads < 1:
        raise UnlocError(f"--threads {args.threads}: must be >= 1")
    ros2_domain = ros2_domain_of(args)
    try:
        predictor = Predictor.from_checkpoint(args.model, device=args.device, fusion=args.fusion,
                                               refine=args.refine)
    except ValueError as exc:
        raise UnlocError(str(exc)) from None
    import torch

    torch.set_num_threads(args.threads)
    check_trained_for(args, tuple(predictor.sensors), sensors, pace)
    # Before subscribing: a slow first prediction would hold up the receivers while the first frames
    # arrive, and a frame replaced before the worker's first of its sensor cannot be told from one
    # sent before it subscribed.
    warm_s = predictor.warm_up()
    opts = options_from_args(args)
    # The receive threads wait for the GIL while a prediction runs Python code; a 1 ms switch
    # interval (default 5 ms) lets them take each frame sooner.
    sys.setswitchinterval(0.001)
    with stop_on_signals() as stop, session_scope(opts) as session:
        settings = WorkerOptions(opts.prefix, name, sensors, pace, args.max_age, ros2_domain=ros2_domain,
                                 ros2_topic=args.ros2_topic)
        worker = Worker(session, predictor, settings)

        def ready() -> None:
            if args.quiet:
                return
            print(f"localize: worker {name!r} ready under {opts.prefix}/ (model {predictor.model_id}, "
                  f"sensors {', '.join(worker.selected)}; warmed up in {warm_s:.1f} s); "
                  f"`unloc sensors --name {name} --status` shows its status", file=sys.stderr, flush=True)

        final = worker.run(stop, on_ready=ready)
    write_summary(args.summary_json, {**final, "transport_ms": worker.transport_summary()})
    if not args.quiet:
        print(worker_text(final))
        print(json.dumps({"localize": final}))
    return 0
