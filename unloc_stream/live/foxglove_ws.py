"""A Foxglove WebSocket server (the protocol the Foxglove app's "Foxglove WebSocket" connection speaks)
that accepts only the browser origins it is told to: `unloc view`'s server.

A browser lets any web page open a WebSocket to 127.0.0.1, and says which page it is in the `Origin`
header of the handshake. A server that accepts every origin lets any page the user opens read the
live stream. This one accepts, by default, clients that send no Origin (a script, a native app) and
pages served from this host (localhost, 127.0.0.1, [::1], file://) or by the Foxglove app
(https://app.foxglove.dev); anything else is answered 403 and counted. `allowed` widens the list
(`*` accepts every origin).

The protocol (foxglove.websocket.v1, also offered as foxglove.sdk.v1): the server sends `serverInfo`
and `advertise` (JSON text messages), the client sends `subscribe` / `unsubscribe`, and each message
goes to each subscription as a binary frame: opcode 0x01, u32 subscription id, u64 log time (ns), the
bytes. Each client has a bounded queue; when it is full the oldest message is dropped (counted), so a
slow client never holds the server up.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import re
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from unloc_stream.errors import NetworkError

SUBPROTOCOLS = ("foxglove.websocket.v1", "foxglove.sdk.v1")
DEFAULT_ORIGINS = ("http://localhost", "https://localhost", "http://127.0.0.1", "https://127.0.0.1",
                   "http://[::1]", "https://[::1]", "file://", "https://app.foxglove.dev")
"""Origins accepted by default, each with any port: this host's pages, and the Foxglove web app."""
BACKLOG = 1024
"""Messages queued per client before the oldest is dropped."""
MAX_CLIENT_MESSAGE = 64 * 1024
"""A client's request (subscribe, unsubscribe) larger than this closes its connection."""
MAX_SUBSCRIPTIONS = 10_000
MAX_CLIENTS = 64
BINARY_SCHEMAS = frozenset({"protobuf", "flatbuffer"})
_DATA_HEAD = struct.Struct("<BIQ")


def origin_matcher(allowed: list[str] | None) -> Callable[[str | None], bool]:
    """Whether a handshake's Origin is accepted: none, a default (any port), or one of `allowed` (exact,
    or `*` for any)."""
    extra = [a.rstrip("/") for a in (allowed or [])]
    if "*" in extra:
        return lambda origin: True
    patterns = [re.compile(re.escape(o) + r"(:\d{1,5})?") for o in DEFAULT_ORIGINS]

    def accept(origin: str | None) -> bool:
        if origin is None:
            return True
        origin = origin.strip().rstrip("/")
        return origin in extra or any(p.fullmatch(origin) for p in patterns)

    return accept


@dataclass
class Channel:
    """One advertised channel."""

    id: int
    topic: str
    encoding: str
    schema_name: str
    schema_encoding: str
    schema: str

    def advert(self) -> dict[str, Any]:
        return {"id": self.id, "topic": self.topic, "encoding": self.encoding, "schemaName": self.schema_name,
                "schema": self.schema, "schemaEncoding": self.schema_encoding}


class _Client:
    def __init__(self, ws: Any) -> None:
        self.ws = ws
        self.subs: dict[int, int] = {}  # subscription id -> channel id
        self.queue: deque[bytes | str] = deque()
        self.wake = asyncio.Event()
        self.dropped = 0

    def push(self, item: bytes | str, control: bool = False) -> None:
        if not control and len(self.queue) >= BACKLOG:
            self.queue.popleft()
            self.dropped += 1
        self.queue.append(item)
        self.wake.set()


class FoxgloveServer:
    """Serve channels to Foxglove clients from a thread of its own; `log` may be called from any thread.

    `on_subscribe(topic)` returns the messages (bytes, log time) to send a client that just subscribed
    to `topic` before any new one (the view's newest of each topic)."""

    def __init__(self, host: str, port: int, name: str = "unloc", allowed_origins: list[str] | None = None,
                 on_subscribe: Callable[[str], list[tuple[bytes, int]]] | None = None) -> None:
        self.host, self.name = host, name
        self.port = port
        self.accept_origin = origin_matcher(allowed_origins)
        self.on_subscribe = on_subscribe
        self.refused: list[str] = []
        self.refused_count = 0
        self.dropped = 0
        self._channels: dict[int, Channel] = {}
        self._clients: set[_Client] = set()
        self._next_id = 1
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._run, name="foxglove-ws", daemon=True)
        self._session = str(time.time_ns())

    # -- lifetime --------------------------------------------------------------------------------

    def start(self) -> FoxgloveServer:
        """Bind and serve; UnlocError when the address cannot be taken."""
        self._thread.start()
        self._ready.wait(30)
        if self._error is not None:
            why = str(self._error).splitlines()[0] if str(self._error) else type(self._error).__name__
            raise NetworkError(f"view: cannot serve on {self.host}:{self.port}: {why}")
        return self

    def stop(self) -> None:
        """Close every connection and the listener."""
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout=10)

    def _run(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as exc:  # bind failures surface in start()
            self._error = exc
            self._ready.set()

    async def _serve(self) -> None:
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        async with serve(self._handler, self.host, self.port, subprotocols=list(SUBPROTOCOLS),
                         process_request=self._check_origin, compression=None,
                         max_size=MAX_CLIENT_MESSAGE, ping_interval=None) as server:
            self.port = int(next(iter(server.sockets)).getsockname()[1])
            self._ready.set()
            await self._stop.wait()
            for client in list(self._clients):
                with contextlib.suppress(Exception):
                    await client.ws.close()

    # -- handshake -------------------------------------------------------------------------------

    def _check_origin(self, connection: Any, request: Any) -> Any:
        origin = request.headers.get("Origin")
        if self.accept_origin(origin) and len(self._clients) < MAX_CLIENTS:
            return None
        self.refused_count += 1
        if len(self.refused) < 20:
            self.refused.append(str(origin)[:200])
        allowed = self.accept_origin(origin)
        why = "too many clients" if allowed else f"origin {str(origin)[:200]!r} is not allowed"
        return connection.respond(403, f"unloc view: {why} (unloc view --allow-origin widens it)\n")

    # -- connections -----------------------------------------------------------------------------

    async def _handler(self, ws: Any) -> None:
        client = _Client(ws)
        self._clients.add(client)
        sender = asyncio.get_running_loop().create_task(self._send_loop(client))
        try:
            client.push(json.dumps({"op": "serverInfo", "name": self.name, "capabilities": [],
                                    "supportedEncodings": [], "metadata": {}, "sessionId": self._session}),
                        control=True)
            if self._channels:
                client.push(json.dumps({"op": "advertise",
                                        "channels": [c.advert() for c in self._channels.values()]}),
                            control=True)
            async for message in ws:
                if isinstance(message, str):
                    self._request(client, message)
        except Exception:  # a client that breaks the protocol or goes away: drop it, serve the rest
            pass
        finally:
            self._clients.discard(client)
            self.dropped += client.dropped
            sender.cancel()
            with contextlib.suppress(BaseException):
                await sender

    async def _send_loop(self, client: _Client) -> None:
        while True:
            await client.wake.wait()
            client.wake.clear()
            while client.queue:
                await client.ws.send(client.queue.popleft())

    def _request(self, client: _Client, text: str) -> None:
        """A client's subscribe or unsubscribe; anything malformed is ignored."""
        try:
            obj = json.loads(text)
        except ValueError:
            return
        if not isinstance(obj, dict):
            return
        if obj.get("op") == "subscribe" and isinstance(obj.get("subscriptions"), list):
            for sub in obj["subscriptions"][:MAX_SUBSCRIPTIONS]:
                if not isinstance(sub, dict):
                    continue
                sid, cid = sub.get("id"), sub.get("channelId")
                if not (_u32(sid) and _u32(cid)) or cid not in self._channels:
                    continue
                if sid not in client.subs and len(client.subs) >= MAX_SUBSCRIPTIONS:
                    continue
                client.subs[sid] = cid
                if self.on_subscribe is not None:
                    for data, log_time in self.on_subscribe(self._channels[cid].topic):
                        client.push(_frame(sid, log_time, data))
        elif obj.get("op") == "unsubscribe" and isinstance(obj.get("subscriptionIds"), list):
            for sid in obj["subscriptionIds"][:MAX_SUBSCRIPTIONS]:
                if _u32(sid):
                    client.subs.pop(sid, None)

    # -- from the view's thread ------------------------------------------------------------------

    def add_channel(self, topic: str, encoding: str, schema_name: str, schema_encoding: str,
                    schema_data: bytes) -> int:
        """Advertise a channel to every client (now and later); its id."""
        if schema_encoding in BINARY_SCHEMAS:
            schema = base64.b64encode(schema_data).decode("ascii")
        else:
            schema = schema_data.decode("utf-8", errors="replace")
        chan = Channel(self._next_id, topic, encoding, schema_name, schema_encoding, schema)
        self._next_id += 1
        self._channels[chan.id] = chan
        advert = json.dumps({"op": "advertise", "channels": [chan.advert()]})
        self._call(lambda: [c.push(advert, control=True) for c in list(self._clients)])
        return chan.id

    def log(self, channel_id: int, data: bytes, log_time: int) -> None:
        """Send a message to every subscription of the channel."""
        def send() -> None:
            for client in list(self._clients):
                for sid, cid in list(client.subs.items()):
                    if cid == channel_id:
                        client.push(_frame(sid, log_time, data))

        self._call(send)

    def _call(self, fn: Callable[[], Any]) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                loop.call_soon_threadsafe(fn)

    @property
    def clients(self) -> int:
        """Connected clients."""
        return len(self._clients)

    def dropped_now(self) -> int:
        """Messages dropped for slow clients so far (closed and open connections)."""
        return self.dropped + sum(c.dropped for c in list(self._clients))


def _u32(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and 0 <= value < 2**32


def _frame(sid: int, log_time: int, data: bytes) -> bytes:
    return _DATA_HEAD.pack(1, sid, max(0, min(int(log_time), 2**64 - 1))) + data
