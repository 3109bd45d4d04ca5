"""A MAVLink link carried over the Zenoh mesh: the datagrams of a local UDP socket put on one
key, and what arrives on another key sent out of that socket (docs/protocol.md, "MAVLink").

Why: sites often reach each other only through their Zenoh routers, with no IP route
between them, so an autopilot's UDP endpoint on the robot's network is unreachable from the
coordinator's site.  The robot's computer (where the autopilot is one hop away) runs one
end, the coordinator the other; each end is a plain UDP socket, so the autopilot (PX4,
ArduPilot, mavlink-router) and the ground station (pymavlink) see ordinary MAVLink over UDP.

    # on the robot: its autopilot listens on 14540 (or sends to us: "udpin:0.0.0.0:14550")
    tunnel = MavlinkTunnel.robot(agent.session, agent.keys, agent.id,
                                 "udpout:127.0.0.1:14540").start()
    # ... and it advertises mavlink {"system": 1, "component": 1, "endpoint": "zenoh"}

The payload is the datagram itself (MAVLink frames, no envelope), at most MAX_DATAGRAM
bytes; a larger one is dropped and counted.  Puts are best effort (congestion control DROP,
express, priority INTERACTIVE_HIGH): MAVLink is made for lossy links and resends by itself.
Only the SDK's two dependencies here, and no parsing of MAVLink.
"""

from __future__ import annotations

import re
import socket
import threading
from contextlib import suppress
from dataclasses import dataclass

import zenoh

from .inbox import Closed, Inbox
from .keys import TUNNEL, Keys

__all__ = ["MavlinkTunnel", "TUNNEL", "MAX_DATAGRAM"]
MAX_DATAGRAM = 2048  # a MAVLink 2 frame is at most 280 bytes; a datagram may hold a few
QUEUE = 64  # datagrams from Zenoh waiting for the socket (beyond it: dropped, counted)
LOCAL = re.compile(r"^(udpin|udpout):([A-Za-z0-9_.-]{1,100}):([0-9]{1,5})\Z")


@dataclass
class Counts:
    """What a tunnel carried: datagrams out to Zenoh, in from Zenoh, and dropped (too big, or
    from Zenoh before a `udpin` end has a peer; a full queue's are in
    `MavlinkTunnel.queue.dropped`)."""

    to_zenoh: int = 0
    from_zenoh: int = 0
    dropped: int = 0


class MavlinkTunnel:
    """One end of a MAVLink link over Zenoh (module docstring).

    `local` is the UDP side, as a pymavlink connection string: `udpout:HOST:PORT` sends to
    that address (an autopilot listening there) and takes replies from it alone;
    `udpin:HOST:PORT` listens there (PORT 0: any free one, see `port`) and answers whoever
    spoke last (a ground station connecting to us, or an autopilot sending to a GCS port).
    """

    def __init__(self, session: zenoh.Session, put_key: str, get_key: str, local: str) -> None:
        m = LOCAL.fullmatch(local) if isinstance(local, str) else None
        if m is None or not 0 <= int(m.group(3)) < 65536:
            raise ValueError(f"tunnel end {local!r:.120} is not udpin|udpout:host:port")
        self.session, self.put_key, self.get_key = session, put_key, get_key
        self.counts = Counts()
        self._stop = threading.Event()
        self.queue = Inbox(QUEUE)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.settimeout(0.2)  # how soon the reading thread sees `close`
        host, port = m.group(2), int(m.group(3))
        self._peer: tuple[str, int] | None = None
        try:
            if m.group(1) == "udpin":
                self._sock.bind((host, port))
            else:  # connected: bound to the interface that reaches it, only its datagrams read
                self._sock.connect((host, port))
                self._peer = self._sock.getpeername()
        except OSError:  # taken, or a host that does not resolve
            self._sock.close()
            raise
        self.port = self._sock.getsockname()[1]
        self._threads: list[threading.Thread] = []

    @classmethod
    def robot(cls, session: zenoh.Session, keys: Keys, agent_id: str,
              autopilot: str) -> MavlinkTunnel:
        """The robot's end: the autopilot's datagrams go up, the ground station's come down."""
        return cls(session, keys.mavlink(agent_id, "up"), keys.mavlink(agent_id, "down"),
                   autopilot)

    @classmethod
    def ground(cls, session: zenoh.Session, keys: Keys, agent_id: str,
               local: str = "udpin:127.0.0.1:0") -> MavlinkTunnel:
        """The ground station's end: a local UDP port its MAVLink connects to
        (`udpout:127.0.0.1:<port>`)."""
        return cls(session, keys.mavlink(agent_id, "down"), keys.mavlink(agent_id, "up"), local)

    @property
    def endpoint(self) -> str:
        """Where a local MAVLink program reaches this end, as a pymavlink connection string."""
        host = self._sock.getsockname()[0]
        return f"udpout:{'127.0.0.1' if host == '0.0.0.0' else host}:{self.port}"

    def start(self) -> MavlinkTunnel:
        self._pub = self.session.declare_publisher(
            self.put_key, congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)
        # the callback is Zenoh's: it only queues (bounded); a thread of ours sends
        self._sub = self.session.declare_subscriber(
            self.get_key, lambda sample: self.queue.put(sample.payload.to_bytes()))
        for target, name in ((self._up, "to zenoh"), (self._down, "from zenoh")):
            t = threading.Thread(target=target, daemon=True, name=f"mavlink tunnel {name}")
            t.start()
            self._threads.append(t)
        return self

    def _up(self) -> None:
        while not self._stop.is_set():
            try:
                data, peer = self._sock.recvfrom(MAX_DATAGRAM + 1)
            except TimeoutError:
                continue
            except OSError:  # closed; or an ICMP "refused" from a peer not listening yet
                if self._stop.is_set():
                    return
                continue
            if len(data) > MAX_DATAGRAM:
                self.counts.dropped += 1
                continue
            self._peer = peer
            self.counts.to_zenoh += 1  # counted first: what it carried, once it is on its way
            try:
                self._pub.put(data)
            except zenoh.ZError:  # the session is closing
                return

    def _down(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.queue.get()
            except Closed:
                return
            peer = self._peer
            if len(data) > MAX_DATAGRAM:
                self.counts.dropped += 1
                continue
            if peer is None:  # udpin: nobody has spoken to us yet, so nowhere to send it
                self.counts.dropped += 1
                continue
            self.counts.from_zenoh += 1
            try:
                self._sock.sendto(data, peer)
            except OSError:  # closed, or nobody listening there (yet)
                if self._stop.is_set():
                    return

    def close(self) -> None:
        """Stop both threads first (a publisher undeclared while a thread puts on it
        raises), then undeclare and close the socket."""
        self._stop.set()
        self.queue.close()
        for t in self._threads:
            t.join(timeout=5)
        for thing in ("_sub", "_pub"):
            with suppress(AttributeError, zenoh.ZError):  # never started; the session closed
                getattr(self, thing).undeclare()
        self._sock.close()

    def __enter__(self) -> MavlinkTunnel:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
