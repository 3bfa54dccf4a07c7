"""Zenoh session configuration from the command line: mode, endpoints, an optional config file.

The default is an embedded peer network on loopback with multicast scouting off, so nothing needs to
run beforehand: the first process takes the well-known endpoint (tcp/127.0.0.1:7447), every later one
connects to it and listens on an ephemeral loopback port that gossip tells the others about.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import re
import socket
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from unloc_stream.errors import ConfigError, InputError
from unloc_stream.topics import DEFAULT_PREFIX

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 7447
MODES = ("peer", "client", "router")
ZENOH_DEFAULT_MAX_MESSAGE = 1 << 30
"""Zenoh's own bound on one received message (1 GiB); a config file that sets another is kept."""


@dataclass
class ZenohOptions:
    """What the user asked for; `build_config` turns it into a zenoh.Config."""

    mode: str = "peer"
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    config_file: str | None = None
    prefix: str = DEFAULT_PREFIX
    shm: bool = True
    """Zenoh's shared-memory transport for large messages (its default); `--no-shm` turns it off."""


NO_SHM_HELP = (
    "send messages over 3 kB through the socket, not Zenoh's shared memory (which is on by default, as "
    "in Zenoh, and cut the six sensor streams' receive p50 6-8x on this project's 2-core machine; see "
    "docs/live.md)"
)


def add_zenoh_arguments(parser: argparse.ArgumentParser, prefix: bool = True) -> None:
    """Add --mode, --connect, --listen, --zenoh-config (and --prefix) to a subcommand's parser."""
    group = parser.add_argument_group("zenoh")
    group.add_argument("--mode", choices=MODES, default=None,
                       help="session mode (default: peer, or the config file's)")
    group.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                       help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeat or comma-separate)")
    group.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                       help="endpoint to listen on, e.g. tcp/127.0.0.1:7448 (repeat or comma-separate)")
    group.add_argument("--zenoh-config", default=None, metavar="FILE",
                       help="a Zenoh JSON5 config file; --mode/--connect/--listen override its values")
    group.add_argument("--no-shm", dest="shm", action="store_false", default=argparse.SUPPRESS,
                       help=NO_SHM_HELP)
    if prefix:
        group.add_argument("--prefix", default=DEFAULT_PREFIX,
                           help="key prefix: topic /radar is the Zenoh key PREFIX/radar")


def options_from_args(args: argparse.Namespace) -> ZenohOptions:
    """Collect the zenoh options of a parsed command line."""
    prefix = getattr(args, "prefix", DEFAULT_PREFIX) or DEFAULT_PREFIX
    check_prefix(prefix)
    return ZenohOptions(
        mode=args.mode or "",
        connect=_split(args.connect),
        listen=_split(args.listen),
        config_file=args.zenoh_config,
        prefix=prefix.strip("/"),
        shm=bool(getattr(args, "shm", True)),
    )


def check_prefix(prefix: str) -> None:
    """A prefix is a plain key expression: no wildcards, no empty chunks."""
    chunks = prefix.strip("/").split("/")
    bad = [c for c in chunks if not c or any(ch in c for ch in "*$?#")]
    if bad:
        raise ConfigError(f"--prefix {prefix!r}: chunk {bad[0]!r} is empty or holds a wildcard (* $ ? #)")


def _split(values: list[str] | None) -> list[str]:
    out: list[str] = []
    for value in values or []:
        out.extend(v.strip() for v in value.split(",") if v.strip())
    return out


def port_is_free(host: str, port: int) -> bool:
    """True when nothing listens on host:port (so this process may take it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError:
            return False
    return True


def free_port(host: str = DEFAULT_HOST) -> int:
    """An ephemeral TCP port that is free right now (for tests and the pipeline)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def resolve_endpoints(opts: ZenohOptions, mode: str) -> tuple[list[str], list[str]]:
    """(connect, listen) after applying the loopback defaults where the user gave neither."""
    connect, listen = list(opts.connect), list(opts.listen)
    if connect or listen:
        if mode == "peer" and not listen:
            # Peers do not route for each other: each must be reachable for gossip to make the mesh.
            listen = [f"tcp/{DEFAULT_HOST}:0"]
        return connect, listen
    well_known = f"tcp/{DEFAULT_HOST}:{DEFAULT_PORT}"
    if mode == "client":
        return [well_known], []
    if mode == "router":
        return [], [well_known]
    if port_is_free(DEFAULT_HOST, DEFAULT_PORT):
        return [], [well_known]
    return [well_known], [f"tcp/{DEFAULT_HOST}:0"]


def config_dict(opts: ZenohOptions) -> dict[str, Any]:
    """The settings this project writes into a Zenoh config (the rest stays Zenoh's default)."""
    mode = opts.mode or "peer"
    connect, listen = resolve_endpoints(opts, mode)
    return {"mode": mode, "connect/endpoints": connect, "listen/endpoints": listen}


def build_config(opts: ZenohOptions) -> Any:
    """A zenoh.Config: the file (if any), then mode/endpoints, multicast scouting off unless the file says."""
    import zenoh

    if opts.config_file:
        path = Path(opts.config_file)
        if not path.is_file():
            raise InputError(f"{path}: zenoh config file not found")
        try:
            cfg = zenoh.Config.from_file(str(path))
        except Exception as exc:
            raise ConfigError(f"{path}: not a valid Zenoh config: {zenoh_reason(exc)}") from exc
        file_mode = _json_or_none(cfg, "mode")
        mode = opts.mode or file_mode or "peer"
        file_connect = _endpoint_list(cfg, "connect/endpoints")
        file_listen = _endpoint_list(cfg, "listen/endpoints")
        scouting_set = _json_or_none(cfg, "scouting/multicast/enabled") is not None
        if file_connect or file_listen:
            opts = ZenohOptions(mode, opts.connect or list(file_connect), opts.listen or list(file_listen),
                                opts.config_file, opts.prefix, opts.shm)
    else:
        cfg = zenoh.Config()
        mode = opts.mode or "peer"
        scouting_set = False
    settings = config_dict(ZenohOptions(mode, opts.connect, opts.listen, None, opts.prefix))
    options = {"mode": "--mode", "connect/endpoints": "--connect", "listen/endpoints": "--listen"}
    for key, value in settings.items():
        try:
            cfg.insert_json5(key, json.dumps(value))
        except Exception as exc:
            shown = " ".join(value) if isinstance(value, list) else value
            raise ConfigError(f"{options[key]} {shown}: Zenoh refuses it (an endpoint is "
                             f"PROTOCOL/ADDRESS:PORT, e.g. tcp/127.0.0.1:7447)") from exc
    try:
        if not scouting_set:
            cfg.insert_json5("scouting/multicast/enabled", "false")
        if _json_or_none(cfg, "transport/link/rx/max_message_size") == ZENOH_DEFAULT_MAX_MESSAGE:
            # A peer's message is allocated before anyone sees it: at most the record limit (limits.py).
            from unloc_stream.limits import max_record_bytes

            cfg.insert_json5("transport/link/rx/max_message_size", str(max_record_bytes()))
        if not opts.shm:
            cfg.insert_json5("transport/shared_memory/enabled", "false")
    except Exception as exc:
        raise ConfigError(f"zenoh config: {zenoh_reason(exc)}") from exc
    return cfg


def _endpoint_list(cfg: Any, key: str) -> list[str]:
    """The endpoints a config file lists; [] where it lists none (Zenoh then reports its per-mode
    defaults as a map, {"router": [...], "peer": [...]}, which must not be read as endpoints)."""
    value = _json_or_none(cfg, key)
    return [str(v) for v in value] if isinstance(value, list) else []


def _json_or_none(cfg: Any, key: str) -> Any:
    with contextlib.suppress(Exception):
        return json.loads(cfg.get_json(key))
    return None


def open_session(opts: ZenohOptions) -> Any:
    """Open a zenoh.Session (use it as a context manager so it is always closed)."""
    import zenoh

    cfg = build_config(opts)
    try:
        return zenoh.open(cfg)
    except Exception as exc:
        where = ", ".join(opts.connect or opts.listen) or "the default loopback endpoint"
        why = zenoh_reason(exc)
        if opts.mode == "client" and not opts.connect and "No peer specified" in why:
            why = "a client needs --connect with the router's endpoint (e.g. tcp/127.0.0.1:7447)"
        raise InputError(f"zenoh: cannot open a {opts.mode or 'peer'} session on {where}: {why}") from exc


def zenoh_reason(exc: BaseException) -> str:
    """Zenoh's error text in one line: the JSON5 parser's place and reason, without the Rust source path."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    place = next((m.groups() for ln in lines if (m := re.match(r"-->\s*(\d+):(\d+)", ln))), None)
    reason = next((ln[1:].strip() for ln in lines if ln.startswith("=")), lines[0] if lines else repr(exc))
    reason = re.sub(r" at /\S+\.rs:\d+\.?$", "", reason)
    return f"line {place[0]}, column {place[1]}: {reason}" if place else reason


@contextlib.contextmanager
def session_scope(opts: ZenohOptions) -> Iterator[Any]:
    """An open session for a command's work, closed at the end. A peer that hangs (stopped, not dead)
    can make closing time out; the work is done by then, so that is a warning, not a traceback."""
    import zenoh

    session = open_session(opts)
    try:
        yield session
    finally:
        try:
            session.close()
        except zenoh.ZError as exc:
            print(f"zenoh: closing the session: {zenoh_reason(exc)} (a peer did not answer; "
                  "exiting anyway)", file=sys.stderr)


def child_arguments(opts: ZenohOptions) -> list[str]:
    """The command-line flags that give a child process the same Zenoh options."""
    out = ["--prefix", opts.prefix]
    if opts.mode:
        out += ["--mode", opts.mode]
    for ep in opts.connect:
        out += ["--connect", ep]
    for ep in opts.listen:
        out += ["--listen", ep]
    if opts.config_file:
        out += ["--zenoh-config", opts.config_file]
    if not opts.shm:
        out.append("--no-shm")
    return out
