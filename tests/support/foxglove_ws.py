"""A Foxglove WebSocket client, as Foxglove itself speaks the protocol: it reads serverInfo and
every advertise, subscribes to each channel as it is advertised, and decodes the binary
messageData frames (opcode 1, subscription id u32 LE, log time u64 LE, payload).

It runs its own asyncio loop on a thread and keeps what arrived, so a test waits on it with
`support.fleet.wait` like on anything else of the bus (readiness, never a fixed sleep).
"""

from __future__ import annotations

import asyncio
import json
import re
import struct
import threading
from dataclasses import dataclass, field

import aiohttp

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")  # the SDK's, then the older name
MESSAGE_DATA = 0x01
HEADER = struct.Struct("<BIQ")
STATUS_ERROR = 2  # a status message's level: 0 info, 1 warning, 2 error
# foxglove-sdk 0.30.3 sometimes refuses, with this status, a subscription to a channel it has
# just advertised and never withdrawn, when the channel was made while the client connected
# (105 of 187,860 subscriptions in a stress of channels made every 0.5 ms; a race in the SDK).
# The channel stays advertised, so the client subscribes again, as any client may, after a
# pause that grows with each refusal (immediate retries were all refused on a loaded machine:
# a fresh-clone run beside a CPU hog at load 5); a channel refused MAX_RETRIES times is
# reported in `errors`.
UNKNOWN_CHANNEL = re.compile(r"Unknown channel ID: (\d+)")
MAX_RETRIES = 8
RETRY_PAUSE_S = 0.02  # times the number of refusals so far: 0.72 s over all eight


@dataclass
class Received:
    """One messageData frame, with the channel it was advertised as."""

    channel: dict
    log_time_ns: int
    data: dict

    @property
    def topic(self) -> str:
        return self.channel["topic"]


@dataclass
class FoxgloveClient:
    """Connects to `url`; `start()` returns once serverInfo has arrived."""

    url: str
    protocol: str | None = None
    server_info: dict | None = None
    channels: dict[int, dict] = field(default_factory=dict)  # channel id → advertisement
    received: list[Received] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)  # frames that broke the protocol
    unadvertised: list[dict] = field(default_factory=list)  # channels withdrawn

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        self._ready = threading.Event()
        self._subscriptions: dict[int, int] = {}  # subscription id → channel id
        self._retries: dict[int, int] = {}  # channel id → subscriptions refused
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._main, name="foxglove-client", daemon=True)

    def start(self, timeout: float = 30.0) -> FoxgloveClient:
        self._thread.start()
        if not self._ready.wait(timeout):
            raise TimeoutError(f"no serverInfo from {self.url} within {timeout} s")
        if self.server_info is None:
            raise ConnectionError("; ".join(self.errors) or f"{self.url}: connection closed")
        return self

    def close(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout=10)

    def __enter__(self) -> FoxgloveClient:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def messages(self, topic: str | None = None) -> list[Received]:
        with self._lock:
            return [m for m in self.received if topic is None or m.topic == topic]

    def topics(self) -> set[str]:
        with self._lock:
            return {m.topic for m in self.received}

    # ------------------------------------------------------------------ its own loop
    def _main(self) -> None:
        try:
            asyncio.run(self._run())
        except Exception as exc:  # reported to the test through start() or errors
            self.errors.append(f"{type(exc).__name__}: {exc}")
        finally:
            self._ready.set()

    async def _run(self) -> None:
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        async with aiohttp.ClientSession() as http, \
                http.ws_connect(self.url, protocols=SUBPROTOCOLS, max_msg_size=0) as ws:
            self.protocol = ws.protocol
            stopping = asyncio.ensure_future(self._stop.wait())
            while not self._stop.is_set():
                receiving = asyncio.ensure_future(ws.receive())
                await asyncio.wait({receiving, stopping}, return_when=asyncio.FIRST_COMPLETED)
                if not receiving.done():
                    receiving.cancel()
                    break
                msg = receiving.result()
                if msg.type == aiohttp.WSMsgType.TEXT:
                    await self._on_text(ws, json.loads(msg.data))
                elif msg.type == aiohttp.WSMsgType.BINARY:
                    self._on_binary(msg.data)
                else:  # closed or an error
                    break
            stopping.cancel()

    async def _on_text(self, ws, op: dict) -> None:
        kind = op.get("op")
        if kind == "serverInfo":
            self.server_info = op
            self._ready.set()
        elif kind == "advertise":
            subscribe = []
            with self._lock:
                for ch in op["channels"]:
                    self.channels[ch["id"]] = ch
                    sid = len(self._subscriptions) + 1
                    self._subscriptions[sid] = ch["id"]
                    subscribe.append({"id": sid, "channelId": ch["id"]})
            await ws.send_str(json.dumps({"op": "subscribe", "subscriptions": subscribe}))
        elif kind == "unadvertise":
            with self._lock:
                for cid in op["channelIds"]:
                    self.unadvertised.append(self.channels.pop(cid, {"id": cid}))
        elif kind == "status" and op.get("level", 0) >= STATUS_ERROR:
            refused = UNKNOWN_CHANNEL.fullmatch(op.get("message", ""))
            with self._lock:
                cid = int(refused.group(1)) if refused else None
                retry = cid in self.channels and self._retries.get(cid, 0) < MAX_RETRIES
                # a refused subscription to a channel the server has withdrawn since (one we
                # subscribed to, no longer advertised) is the withdrawal, not a fault
                gone = refused is not None and cid not in self.channels and \
                    cid in self._subscriptions.values()
                if retry:
                    self._retries[cid] = self._retries.get(cid, 0) + 1
                    sid = len(self._subscriptions) + 1
                    self._subscriptions[sid] = cid
                elif not gone:
                    self.errors.append(f"server: {op.get('message')}")
            if retry:
                await asyncio.sleep(RETRY_PAUSE_S * self._retries[cid])
                await ws.send_str(json.dumps({"op": "subscribe",
                                              "subscriptions": [{"id": sid, "channelId": cid}]}))

    def _on_binary(self, frame: bytes) -> None:
        if frame[0] != MESSAGE_DATA:
            return  # time, service responses: not asked for
        _, sid, log_time = HEADER.unpack_from(frame)
        with self._lock:
            channel = self.channels.get(self._subscriptions.get(sid, -1))
            if channel is None:
                self.errors.append(f"message for unknown subscription {sid}")
                return
            try:
                data = json.loads(frame[HEADER.size:])
            except ValueError:
                self.errors.append(f"a message on {channel['topic']} is not JSON")
                return
            self.received.append(Received(channel, log_time, data))
