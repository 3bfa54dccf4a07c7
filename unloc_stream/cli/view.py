"""Serve the live system to the Foxglove app over its WebSocket protocol, so a user watches the worker live.

Every topic under the prefix is forwarded with the schema its publisher announces: sensor frames,
ground truth, the worker's poses, estimates and status; for each worker, /unloc/view/error/<name>
gives the estimate's error against the ground truth of its pacing frame when the replay carries it.
In Foxglove: Open connection -> Foxglove WebSocket -> ws://127.0.0.1:8765.

A browser lets any web page connect to a local WebSocket; the view accepts only clients without an
Origin (scripts, native apps), pages from this host (localhost, 127.0.0.1, [::1], file://) and the
Foxglove web app (https://app.foxglove.dev, any port). --allow-origin adds others (`*`: any page).
"""

from __future__ import annotations

import argparse

from unloc_stream.live.config import add_zenoh_arguments

EXAMPLES = """examples:
  unloc view
  unloc view --port 8766 --prefix unloc/car1
  unloc view --host 0.0.0.0 --mode client --connect tcp/127.0.0.1:7447
  unloc view --allow-origin https://lichtblick.example.org   # a self-hosted viewer's page
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `unloc view`."""
    parser.add_argument("--port", type=int, default=8765, help="WebSocket port (0: any free port)")
    parser.add_argument("--host", default="127.0.0.1", help="address to serve on")
    parser.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                        help="also accept WebSocket clients from this browser origin (exact, such as "
                             "https://viewer.example.org; repeat it; '*' accepts any page: then any web page "
                             "the user opens can read the live stream)")
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Serve until SIGINT/SIGTERM."""
    from unloc_stream.errors import ConfigError
    from unloc_stream.live.config import options_from_args, session_scope
    from unloc_stream.live.signals import stop_on_signals
    from unloc_stream.live.view import LiveView, log_line

    if not 0 <= args.port <= 65535:
        raise ConfigError(f"--port {args.port}: not a TCP port")
    bad = [o for o in args.allow_origin if o != "*" and "://" not in o]
    if bad:
        raise ConfigError(f"--allow-origin {bad[0]!r}: an origin is SCHEME://HOST[:PORT] (or '*')")
    opts = options_from_args(args)
    with stop_on_signals() as stop, session_scope(opts) as session:
        view = LiveView(session, opts.prefix, args.host, args.port, allowed_origins=args.allow_origin)
        forwarded = view.run(stop, on_ready=lambda: print(log_line(view), flush=True))
    dropped = view.dropped + view.server.dropped_now()
    parts = [f"view: forwarded {forwarded} messages"]
    if dropped:
        parts.append(f"dropped {dropped} that came faster than they could be sent")
    if view.bad:
        parts.append(f"{view.bad} malformed message(s) not shown")
    if view.server.refused_count:
        parts.append(f"refused {view.server.refused_count} connection(s) from other origins "
                     f"({', '.join(view.server.refused[:3])}; --allow-origin accepts one)")
    print("; ".join(parts), flush=True)
    return 0
