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

from unloc_stream.cli.arguments import (
    add_device_argument,
    add_fusion_argument,
    add_quiet_argument,
    add_refine_argument,
    add_ros2_arguments,
    settings_from_file_or_args,
)
from unloc_stream.device import check_device
from unloc_stream.errors import InputError, UnlocError
from unloc_stream.live.config import add_zenoh_arguments

EXAMPLES = """examples:
  unloc localize --model model.pt
  unloc localize --model model.pt --sensors L1,C1,R --name car1
  unloc localize --model model.pt --sensors R --pace radar --max-age 0.5
  unloc localize --model model.pt --fusion mean      # equal weights instead of the held-out ones
  unloc localize --model model.pt --rig drive.mcap   # the topics and rates of that drive's sensors
  unloc localize --model model.pt --mode client --connect tcp/127.0.0.1:7447
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `unloc localize`."""
    parser.add_argument("--model", type=Path, metavar="CKPT", help="the UnLoc checkpoint (needed)")
    parser.add_argument("--settings", type=Path, default=None, metavar="FILE.json",
                        help="take the worker's settings from this file (WorkerSettings.to_json, as `unloc "
                             "pipeline` gives its worker) instead of the options of the model and sensors")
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
    parser.add_argument("--rig", type=Path, default=None, metavar="DRIVE.mcap",
                        help="a converted drive whose recorded rig gives the sensors' topics and nominal "
                             "rates (else the rig the model was trained on, else the project's rig)")
    parser.add_argument("--summary-json", default=None, metavar="PATH", help="write the final status here")
    add_quiet_argument(parser, "no ready line on stderr and no final status on stdout (warnings stay)")
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Serve until SIGINT/SIGTERM; print the final status."""
    from unloc_stream.live.config import options_from_args, session_scope
    from unloc_stream.live.signals import stop_on_signals, write_summary
    from unloc_stream.live.summaries import worker_text
    from unloc_stream.live.worker import Predictor, Worker, WorkerOptions
    from unloc_stream.live.worker_settings import WorkerSettings
    from unloc_stream.rig import rig_of_file

    settings = settings_from_file_or_args(WorkerSettings, args, "--model CKPT", args.model)
    name = settings.name
    if not settings.model.is_file():
        raise InputError(f"{settings.model}: no such checkpoint")
    sensors, pace = settings.chosen()
    check_device(settings.device)
    try:
        predictor = Predictor.from_checkpoint(settings.model, device=settings.device, fusion=settings.fusion,
                                               refine=settings.refine)
    except ValueError as exc:
        raise UnlocError(str(exc)) from None
    import torch

    torch.set_num_threads(settings.threads)
    settings.check_trained_for(predictor.sensor_set or tuple(predictor.sensors))
    sensors, pace = settings.chosen(predictor.sensor_set)
    rig = rig_of_file(settings.rig) if settings.rig is not None else None
    # Before subscribing: a slow first prediction would hold up the receivers while the first frames
    # arrive, and a frame replaced before the worker's first of its sensor cannot be told from one
    # sent before it subscribed.
    warm_s = predictor.warm_up()
    opts = options_from_args(args)
    # The receive threads wait for the GIL while a prediction runs Python code; a 1 ms switch
    # interval (default 5 ms) lets them take each frame sooner.
    sys.setswitchinterval(0.001)
    with stop_on_signals() as stop, session_scope(opts) as session:
        options = WorkerOptions(opts.prefix, name, sensors, pace, settings.max_age,
                                ros2_domain=settings.ros2_domain, ros2_topic=settings.ros2_topic, rig=rig)
        worker = Worker(session, predictor, options)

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
