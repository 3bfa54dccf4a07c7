"""Get or set the sensors a running worker uses, or read its status, through its Zenoh queryables.

Without options it prints the worker's current selection; --set replaces it for the next prediction
(an unknown name changes nothing and the reply says which); --status prints the worker's state,
estimates and sensors (--json: the replies as JSON, the unloc.WorkerStatus map under "status").
A worker that does not answer within --timeout is an error.
"""

from __future__ import annotations

import argparse
import json

from unloc_stream.errors import ConfigError, NetworkError, UnlocError
from unloc_stream.live.config import add_zenoh_arguments

EXAMPLES = """examples:
  unloc sensors --name worker
  unloc sensors --name worker --set L1,R
  unloc sensors --name car1 --status --prefix unloc/car1
  unloc sensors --name worker --status --json     # the unloc.WorkerStatus map, for scripts
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `unloc sensors`."""
    parser.add_argument("--name", default="worker", help="the worker's name")
    parser.add_argument("--set", default=None, metavar="LIST", help="new selection, e.g. L1,C1,R")
    parser.add_argument("--status", action="store_true", help="print the worker's status")
    parser.add_argument("--json", action="store_true",
                        help='print the replies as one JSON object ({"sensors": [...]}, {"status": {...}})')
    parser.add_argument("--timeout", type=float, default=3.0, metavar="S",
                        help="how long to wait for the worker to answer")
    add_zenoh_arguments(parser)


def query_worker(session: object, key: str, request: dict, timeout_s: float, schema: str | None = None
                 ) -> dict:
    """Send a msgpack request to a queryable until it answers or the time is up (discovery takes a moment).
    The answer comes from the network: UnlocError when it is not a msgpack map, or not a `schema` message."""
    import time

    import msgpack

    from unloc_stream.live.wire import exception_text
    from unloc_stream.mcap import schemas

    def parse(data: bytes) -> dict:
        try:
            obj = msgpack.unpackb(data, raw=False)
        except Exception as exc:
            raise UnlocError(f"{key}: the answer is not msgpack ({exception_text(exc)})") from None
        if not isinstance(obj, dict):
            raise UnlocError(f"{key}: the answer is not a msgpack map")
        if schema is not None:
            schemas.validate(schema, obj)
        return obj

    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        for reply in session.get(key, payload=msgpack.packb(request), timeout=max(0.1, min(0.5, left))):
            if reply.ok is not None:
                return parse(reply.ok.payload.to_bytes())
            err = reply.err
            raise UnlocError(f"{key}: the worker replied with an error: {err.payload.to_string()}")
        if time.monotonic() >= deadline:
            raise NetworkError(f"{key}: no worker answered within {timeout_s:g} s "
                             f"(is it running, with this --name and --prefix?)")
        time.sleep(0.1)


def run(args: argparse.Namespace) -> int:
    """Query the worker; exit 2 when it does not answer or refuses the new selection."""
    from unloc_stream.live.config import options_from_args, session_scope
    from unloc_stream.live.summaries import status_text
    from unloc_stream.live.worker import sensors_key, status_key
    from unloc_stream.live.worker_settings import check_name

    name = check_name(args.name)
    if not args.timeout > 0:
        raise ConfigError(f"--timeout {args.timeout}: must be > 0 seconds")
    opts = options_from_args(args)
    out: dict = {}
    with session_scope(opts) as session:
        if args.set is not None:
            names = [n.strip() for n in args.set.split(",") if n.strip()]
            reply = query_worker(session, sensors_key(opts.prefix, name), {"op": "set", "sensors": names},
                                 args.timeout, "unloc.SensorsReply")
            if not reply.get("ok"):
                raise ConfigError(f"worker {name!r} refused --set {args.set}: {reply.get('error')} "
                                 f"(selection stays {','.join(reply.get('sensors', []))})")
            out["sensors"] = reply["sensors"]
        elif not args.status:
            out["sensors"] = query_worker(session, sensors_key(opts.prefix, name), {"op": "get"},
                                          args.timeout, "unloc.SensorsReply")["sensors"]
        if args.status:
            out["status"] = query_worker(session, status_key(opts.prefix, name), {"op": "status"},
                                         args.timeout, "unloc.WorkerStatus")
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        if "sensors" in out:
            verb = "now uses" if args.set is not None else "uses"
            print(f"worker {name} {verb} {', '.join(out['sensors']) or 'no sensor'}")
        if "status" in out:
            print(status_text(out["status"]))
    return 0
