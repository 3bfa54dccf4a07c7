"""The Zenoh wire format and session configuration (no network needed)."""

from __future__ import annotations

import argparse
import json
import os
import signal

import msgpack
import pytest

from unloc_stream.errors import UnlocError
from unloc_stream.live.config import (
    ZenohOptions,
    add_zenoh_arguments,
    build_config,
    config_dict,
    open_session,
    options_from_args,
    port_is_free,
)
from unloc_stream.live.signals import stop_on_signals
from unloc_stream.live.wire import SchemaInfo, WireTimes, parse_encoding, schema_key, zenoh_encoding


def test_encoding_names_message_encoding_and_schema() -> None:
    enc = zenoh_encoding("protobuf", "foxglove.PointCloud")
    assert enc == "application/protobuf;foxglove.PointCloud"
    assert parse_encoding(enc) == ("protobuf", "foxglove.PointCloud")
    assert parse_encoding(zenoh_encoding("json", "unloc.PoseEstimate")) == ("json", "unloc.PoseEstimate")
    assert parse_encoding(zenoh_encoding("ros2msg", "std_msgs/String")) == ("ros2msg", "std_msgs/String")
    with pytest.raises(ValueError, match="not an MCAP message encoding"):
        parse_encoding("zenoh/bytes")


def test_attachment_round_trip_keeps_times() -> None:
    t = WireTimes(1547131046353776000, 1547131046353777000, 42, "/radar")
    raw = t.pack()
    assert msgpack.unpackb(raw) == {"log_time": 1547131046353776000, "publish_time": 1547131046353777000,
                                    "sequence": 42, "topic": "/radar"}
    assert WireTimes.unpack(raw) == t


@pytest.mark.parametrize("raw, why", [
    (None, "no attachment"),
    (b"\xc1garbage", "not msgpack"),
    (b"\xc1", "not msgpack: FormatError$"),  # msgpack's error without a message: its type says it
    (msgpack.packb([1, 2]), "not a msgpack map"),
    (msgpack.packb({"topic": "/radar"}), "missing"),
    (msgpack.packb({"log_time": -5, "topic": "/radar"}), "out of range"),
    (msgpack.packb({"log_time": 5, "topic": "radar"}), "not an MCAP topic"),
])
def test_bad_attachments_are_value_errors(raw: bytes | None, why: str) -> None:
    with pytest.raises(ValueError, match=why):
        WireTimes.unpack(raw)


def test_schema_info_round_trip_and_key() -> None:
    info = SchemaInfo("/velodyne_left", "foxglove.PointCloud", "protobuf", "protobuf", b"\x0a\x01\x00")
    assert SchemaInfo.unpack(info.pack()) == info
    assert schema_key("unloc/car", "/velodyne_left") == "unloc/car/_schema/velodyne_left"


def _parse(argv: list[str]) -> ZenohOptions:
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser)
    return options_from_args(parser.parse_args(argv))


def test_peer_default_is_loopback_without_multicast() -> None:
    opts = _parse([])
    cfg = build_config(opts)
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    listen = json.loads(cfg.get_json("listen/endpoints"))
    connect = json.loads(cfg.get_json("connect/endpoints"))
    assert all("127.0.0.1" in ep for ep in listen + connect)
    if port_is_free("127.0.0.1", 7447):
        assert listen == ["tcp/127.0.0.1:7447"] and connect == []
    else:
        assert connect == ["tcp/127.0.0.1:7447"] and listen == ["tcp/127.0.0.1:0"]


def test_explicit_endpoints_and_modes() -> None:
    opts = _parse(["--mode", "client", "--connect", "tcp/127.0.0.1:9001,tcp/127.0.0.1:9002"])
    assert config_dict(opts) == {"mode": "client", "connect/endpoints": ["tcp/127.0.0.1:9001",
                                                                         "tcp/127.0.0.1:9002"],
                                 "listen/endpoints": []}
    peer = config_dict(_parse(["--connect", "tcp/127.0.0.1:9001"]))
    assert peer["listen/endpoints"] == ["tcp/127.0.0.1:0"]
    router = config_dict(_parse(["--mode", "router", "--listen", "tcp/127.0.0.1:9003"]))
    assert router == {"mode": "router", "connect/endpoints": [], "listen/endpoints": ["tcp/127.0.0.1:9003"]}


def test_config_file_is_read_and_overridden(tmp_path) -> None:
    path = tmp_path / "z.json5"
    path.write_text('{ mode: "router", listen: { endpoints: ["tcp/127.0.0.1:9100"] } }')
    cfg = build_config(_parse(["--zenoh-config", str(path)]))
    assert json.loads(cfg.get_json("mode")) == "router"
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:9100"]
    argv = ["--zenoh-config", str(path), "--mode", "peer", "--listen", "tcp/127.0.0.1:9101"]
    cfg = build_config(_parse(argv))
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:9101"]
    # A file that lists no endpoints: Zenoh reports its per-mode defaults as a map, not a list.
    bare = tmp_path / "bare.json5"
    bare.write_text('{ mode: "router" }')
    cfg = build_config(_parse(["--zenoh-config", str(bare)]))
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]


def test_shared_memory_transport_is_zenohs_default_and_no_shm_turns_it_off(tmp_path) -> None:
    from unloc_stream.live.config import child_arguments

    def shm(argv: list[str]) -> bool:
        return json.loads(build_config(_parse(argv)).get_json("transport/shared_memory/enabled"))

    off = tmp_path / "off.json5"
    off.write_text('{ mode: "router", transport: { shared_memory: { enabled: false } } }')
    assert shm([]) is True and shm(["--no-shm"]) is False
    assert shm(["--zenoh-config", str(off)]) is False  # the file's own setting stands
    assert "--no-shm" in child_arguments(_parse(["--no-shm"]))
    assert "--no-shm" not in child_arguments(_parse([]))


def test_bad_config_and_prefix_are_one_line_errors(tmp_path) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "peer", listen: { endpoints: [ }')
    with pytest.raises(UnlocError) as caught:
        build_config(_parse(["--zenoh-config", str(bad)]))
    # The parser's place and reason, without Zenoh's Rust source path.
    assert str(caught.value) == (f"{bad}: not a valid Zenoh config: line 1, column 40: expected array, "
                                 "boolean, null, number, object, or string")
    with pytest.raises(UnlocError, match="a client needs --connect with the router's endpoint"):
        open_session(_parse(["--mode", "client", "--listen", "tcp/127.0.0.1:0"]))
    with pytest.raises(UnlocError, match="not found"):
        build_config(_parse(["--zenoh-config", str(tmp_path / "missing.json5")]))
    with pytest.raises(UnlocError, match="wildcard"):
        _parse(["--prefix", "unloc/*"])
    with pytest.raises(UnlocError, match=r"^--listen garbage: Zenoh refuses it \(an endpoint is PROTOCOL/"):
        build_config(_parse(["--listen", "garbage"]))
    with pytest.raises(UnlocError, match=r"^--connect tcp/127.0.0.1:1 nonsense: Zenoh refuses it"):
        build_config(_parse(["--connect", "tcp/127.0.0.1:1", "--connect", "nonsense"]))


def test_a_session_that_cannot_close_in_time_is_a_warning(monkeypatch, capsys) -> None:
    """A hung peer can make Zenoh's close time out once the work is done: one line, no traceback."""
    import zenoh

    from unloc_stream.live import config as zenoh_config
    class Hung:
        def close(self) -> None:
            raise zenoh.ZError("close operation timed out!")

    monkeypatch.setattr(zenoh_config, "open_session", lambda opts: Hung())
    with zenoh_config.session_scope(_parse([])) as session:
        assert isinstance(session, Hung)
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["zenoh: closing the session: close operation timed out! (a peer did not answer; "
                   "exiting anyway)"]


def test_stop_on_signals_sets_the_event_and_restores_the_handlers() -> None:
    before = signal.getsignal(signal.SIGTERM)
    with stop_on_signals() as stop:
        assert not stop.is_set()
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.wait(5.0)
    assert signal.getsignal(signal.SIGTERM) is before
