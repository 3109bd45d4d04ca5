"""Foxglove live: one fleet's bus served over the Foxglove WebSocket protocol (`foxglove-sdk`).

Foxglove is the viewer robotics teams already use for our MCAP logs; this lets them watch the
live fleet there too, with the same channels the recorder writes (docs/console.md,
"Foxglove"):

- every bus message type on its key (topic = the Zenoh key, as in the logs), JSON with the
  same bundled JSON Schema, schema named as in the logs, the channel's metadata
  `message_type` holding the tag; presence (liveliness) as `presence/1` on `.../alive`;
- every robot's `pose/1` and every task site of `task_set/1` also as `foxglove.LocationFix`
  (`coalition_fleet.location_fix`) on `/fleet/<fleet>/robot/<id>/location` and
  `/fleet/<fleet>/task/<name>/location`, which Foxglove's Map panel draws.

A Zenoh client (no router of its own).  The Zenoh callbacks only copy what arrived onto a
bounded inbox (`coalition_agent.inbox`); the bridge's own thread decodes and checks it
(`protocol.Inbound`: identity from the key, the payload against its schema) and logs to the
server, so a slow check never holds up Zenoh.  Bad messages are counted as rejections and
never sent.  The live protocol keeps nothing for late subscribers, so when a client
subscribes to a channel the last message of that channel is sent again: a Map panel opened
after the task set was published still shows the task sites.  Module name: `foxglove`
itself is the SDK's.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import foxglove
import msgpack
import zenoh
from coalition_agent import client_config
from coalition_agent.inbox import Closed, Inbox
from foxglove.websocket import ServerListener

from coalition_fleet import location_fix
from coalition_fleet.allocation.documents import bundled
from coalition_fleet.location_fix import Located
from coalition_fleet.protocol import MESSAGES, Inbound, Keys, Record, Rejected, Rejections

log = logging.getLogger("coalition_fleet.console.foxglove_bridge")
DEFAULT_PORT = 8766  # beside the operator console's 8765 (Foxglove's own default is 8765)
MAX_QUEUED = 100_000  # samples waiting for the bridge's thread; beyond: dropped, counted
ASK_S = 5.0  # how long the coordinator may take to answer the bridge's first questions
MAX_CHANNELS = 100_000  # topics served (10,000 robots of 8 keys and a location each fit)


@dataclass
class _Channel:
    """A served topic and the last message sent on it (sent again to a new subscriber)."""

    channel: foxglove.Channel
    last: bytes | None = None
    last_ns: int = 0


@dataclass
class BridgeCounts:
    """What the bridge did: for the command's exit line and for tests."""

    messages: int = 0  # logged to the server (bus messages and location fixes)
    located: int = 0  # of which location fixes
    resent: int = 0  # last messages sent again to a new subscriber
    dropped: int = 0  # samples lost to a full queue
    by_type: dict[str, int] = field(default_factory=dict)


class _Listener(ServerListener):
    """The server's callbacks, on the SDK's thread: they only enqueue.  (The SDK calls every
    method of the protocol; the base class's do nothing.)"""

    def __init__(self, put) -> None:
        self._put = put

    def on_subscribe(self, client, channel) -> None:
        self._put(("resend", channel.id))


class FoxgloveBridge:
    """Serve one fleet's bus to Foxglove (see the module docstring); `url` once started."""

    def __init__(self, fleet: str, connect: Sequence[str] = ("tcp/127.0.0.1:7447",), *,
                 host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 config: zenoh.Config | None = None) -> None:
        self.keys = Keys(fleet)
        self.config = config or client_config(connect)
        self.host, self.port = host, port
        self.rejections = Rejections()
        self.counts = BridgeCounts()
        self.inbound = Inbound(self.keys, self.rejections)  # used by the bridge's thread only
        self._inbox = Inbox(MAX_QUEUED)  # full: dropped and counted (counts.dropped)
        self._channels: dict[str, _Channel] = {}  # topic → channel
        self._by_id: dict[int, str] = {}  # channel id → topic
        self._seen: dict[str, tuple[bytes, bytes, Record]] = {}  # key → (payload, JSON, record)
        self._sites: set[str] = set()  # the task-site topics of the last task set
        self._schemas: dict[str, bytes] = {}  # kind → bundled schema, encoded once
        self._context = foxglove.Context()  # our own: nothing else logs to this server
        self.server = None
        self.session: zenoh.Session | None = None
        self._subs: list = []
        self._thread: threading.Thread | None = None
        self._asking: threading.Thread | None = None

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}/"

    def start(self) -> FoxgloveBridge:
        # the port first: a taken one fails before a Zenoh session exists to be left open
        try:
            self.server = foxglove.start_server(
                name=f"coalition-fleet {self.keys.fleet}", host=self.host, port=self.port,
                context=self._context, server_listener=_Listener(self._offer))
        except RuntimeError as exc:  # the SDK's FoxgloveError: a taken port, an unknown host
            msg = str(exc).removeprefix("FoxgloveError: ")
            raise OSError(f"cannot serve Foxglove on {self.host}:{self.port}: {msg}") from None
        self.port = self.server.port
        try:
            self.session = zenoh.open(self.config)
        except zenoh.ZError:
            self.server.stop()
            raise
        self._thread = threading.Thread(target=self._run, name="foxglove", daemon=True)
        self._thread.start()
        s, offer = self.session, self._offer
        self._subs = [
            s.declare_subscriber(f"{self.keys.base}/**", lambda sample: offer(
                ("sample", str(sample.key_expr), sample.payload.to_bytes(),
                 sample.kind == zenoh.SampleKind.PUT, time.time_ns()))),
            s.liveliness().declare_subscriber(self.keys.agents("alive"), lambda sample: offer(
                ("presence", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT,
                 time.time_ns())), history=True)]
        self._asking = threading.Thread(target=self._ask, name="foxglove-ask", daemon=True)
        self._asking.start()
        return self

    def _ask(self) -> None:
        """The task set and the plan as they are now, from the coordinator's queryables: the
        coordinator publishes them only when they change, so a bridge started after that
        would never have the task sites (its own thread: a get waits for the reply)."""
        for leaf, key in (("tasks", self.keys.task_set), ("plan", self.keys.plan)):
            try:
                for reply in self.session.get(self.keys.coordinator(leaf), timeout=ASK_S):
                    if reply.ok is not None:
                        self._offer(("reply", key, reply.ok.payload.to_bytes(),
                                     time.time_ns()))
                        break
            except zenoh.ZError:  # closing: the session is gone
                return

    def close(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except zenoh.ZError:  # the session is closing under us: nothing left to undo
                pass
        self._subs = []
        if self.session is not None:  # first: it ends a question still waiting for a reply
            self.session.close()
        if self._asking is not None:
            self._asking.join(timeout=ASK_S + 1)
            self._asking = None
        self.session = None
        if self._thread is not None:
            self._inbox.close()  # after what is queued
            self._thread.join(timeout=30)
            self._thread = None
        if self.server is not None:
            self.server.stop()
            self.server = None

    def __enter__(self) -> FoxgloveBridge:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ the callbacks' side
    def _offer(self, item: tuple) -> None:
        """Enqueue, never block a Zenoh or SDK thread: a full inbox drops and counts."""
        if not self._inbox.put(item) and not self._inbox.closed:
            self.counts.dropped = self._inbox.dropped

    # ------------------------------------------------------------------ the bridge's thread
    def _run(self) -> None:
        while True:
            try:
                item = self._inbox.get()
            except Closed:
                return
            try:
                if item[0] == "sample":
                    self._on_sample(*item[1:])
                elif item[0] == "presence":
                    self._on_presence(*item[1:])
                elif item[0] == "reply":
                    self._on_reply(*item[1:])
                else:
                    self._resend(item[1])
            except Exception as exc:  # one message must not stop the bridge
                log.exception("foxglove bridge: %s failed", item[0])
                self.rejections.add(str(item[1]), f"internal error ({type(exc).__name__})")

    def _on_sample(self, key: str, payload: bytes, put: bool, at_ns: int) -> None:
        if not put:
            return  # deletes: not messages
        seen = self._seen.get(key)
        if seen is not None and seen[0] == payload:  # a repeat: checked and encoded before
            data, msg = seen[1], seen[2]
        else:
            msg = self.inbound.accept(key, payload)  # the key says who speaks
            if isinstance(msg, Rejected):
                return
            data = json.dumps(msg.to_message(), separators=(",", ":")).encode()
        tag = msg.TAG
        if not self._send(key, MESSAGES[tag], MESSAGES[tag], {"message_type": tag}, data,
                          at_ns):
            return
        self._seen[key] = (payload, data, msg)
        self._count(tag)
        if tag == "pose/1":
            self._locate([location_fix.from_pose(self.keys.fleet, self.keys.agent_id(key),
                                                 msg.to_message(), at_ns, key)], at_ns)
        elif tag == "task_set/1":
            self._task_sites(key, msg.to_message(), at_ns)

    def _on_reply(self, key: str, reply: bytes, at_ns: int) -> None:
        """A queryable's JSON reply, taken as if it had been put on `key` (the same checks,
        msgpack and all); a message already heard live on `key` is newer, and kept."""
        if key in self._seen:
            return
        try:
            payload = msgpack.packb(json.loads(reply), use_bin_type=True)
        except (ValueError, TypeError, RecursionError) as exc:
            self.rejections.add(key, f"a reply that is not JSON ({type(exc).__name__})")
            return
        self._on_sample(key, payload, True, at_ns)

    def _on_presence(self, key: str, alive: bool, at_ns: int) -> None:
        aid = self.keys.agent_id(key)
        if aid is None:
            return
        data = json.dumps({"schema": "presence/1", "agent": aid, "alive": alive},
                          separators=(",", ":")).encode()
        if self._send(key, "presence", "presence", {"message_type": "presence/1"}, data,
                      at_ns):
            self._count("presence/1")

    def _task_sites(self, key: str, msg: dict, at_ns: int) -> None:
        """Each sited task's LocationFix; the channels of sites no longer in the set close
        (Foxglove stops listing them)."""
        located = []
        for task in msg["tasks"]:
            try:
                one = location_fix.site(self.keys.fleet, task, at_ns, key)
            except ValueError as exc:  # a site the map cannot place: left out, counted
                self.rejections.add(key, str(exc))
                continue
            if one is not None:
                located.append(one)
        now = {one.topic for one in located}
        for topic in self._sites - now:
            gone = self._channels.pop(topic, None)
            if gone is not None:
                self._by_id.pop(gone.channel.id(), None)
                gone.channel.close()
        self._sites = now
        self._locate(located, at_ns)

    def _locate(self, located: list[Located], at_ns: int) -> None:
        for one in located:
            data = json.dumps(one.message, separators=(",", ":")).encode()
            if self._send(one.topic, location_fix.SCHEMA_NAME, location_fix.KIND,
                          {"message_type": location_fix.SCHEMA_NAME, "source": one.source},
                          data, at_ns):
                self.counts.located += 1
                self._count(location_fix.SCHEMA_NAME)

    def _send(self, topic: str, schema_name: str, kind: str, metadata: dict[str, str],
              data: bytes, at_ns: int) -> bool:
        """Log `data` on `topic`'s channel (advertised on first use); False if refused."""
        ch = self._channels.get(topic)
        if ch is None:
            if len(self._channels) >= MAX_CHANNELS:
                self.rejections.add(topic, f"more than {MAX_CHANNELS} channels")
                return False
            if kind not in self._schemas:  # self-contained, as in the logs
                self._schemas[kind] = json.dumps(bundled(kind)).encode()
            schema = foxglove.Schema(name=schema_name, encoding="jsonschema",
                                     data=self._schemas[kind])
            ch = self._channels[topic] = _Channel(foxglove.Channel(
                topic, schema=schema, message_encoding="json", context=self._context,
                metadata=metadata))
            self._by_id[ch.channel.id()] = topic
        ch.channel.log(data, log_time=at_ns)
        ch.last, ch.last_ns = data, at_ns
        self.counts.messages += 1
        return True

    def _resend(self, channel_id: int) -> None:
        """A client subscribed: the channel's last message again (it reaches every current
        subscriber of the channel; the SDK has no per-client send)."""
        topic = self._by_id.get(channel_id)
        ch = self._channels.get(topic) if topic is not None else None
        if ch is None or ch.last is None:
            return
        ch.channel.log(ch.last, log_time=ch.last_ns)
        self.counts.resent += 1

    def _count(self, tag: str) -> None:
        self.counts.by_type[tag] = self.counts.by_type.get(tag, 0) + 1
