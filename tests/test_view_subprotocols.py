"""`unloc view`'s WebSocket server speaks to clients of either Foxglove subprotocol name: the SDK's
(foxglove.sdk.v1) and the ws-protocol's (foxglove.websocket.v1: older Lichtblick, the ws-protocol client)."""

from __future__ import annotations

import json

import pytest
from websockets.sync.client import connect

from unloc_stream.live.foxglove_ws import FoxgloveServer


@pytest.fixture
def server():
    srv = FoxgloveServer("127.0.0.1", 0).start()
    try:
        yield srv
    finally:
        srv.stop()


@pytest.mark.parametrize("offered", [["foxglove.websocket.v1"], ["foxglove.sdk.v1"],
                                     ["foxglove.sdk.v1", "foxglove.websocket.v1"]])
def test_either_subprotocol_is_accepted_and_answered_with_the_client_s_choice(server, offered) -> None:
    with connect(f"ws://127.0.0.1:{server.port}", subprotocols=offered, open_timeout=10) as ws:
        assert ws.subprotocol in offered and (len(offered) > 1 or ws.subprotocol == offered[0])
        hello = json.loads(ws.recv(timeout=10))
    assert hello["op"] == "serverInfo" and hello["name"] == "unloc"


def test_an_unknown_subprotocol_is_refused(server) -> None:
    from websockets.exceptions import InvalidHandshake

    with pytest.raises(InvalidHandshake), connect(f"ws://127.0.0.1:{server.port}",
                                                  subprotocols=["foxglove.websocket.v9"], open_timeout=10):
        pass
