"""The coordinator's ends of its aerial units' MAVLink tunnels (docs/protocol.md, "MAVLink").

An agent that advertises `mavlink.endpoint` "zenoh" carries its autopilot's link over the
Zenoh mesh (coalition_agent.tunnel): sites that reach each other only through their routers
still reach each other's autopilots.  Here each such agent gets a local UDP port, the end of
its tunnel, and the MAVLink bridge talks to that port as to any vehicle (`udpout:127.0.0.1:
<port>`), so the bridge knows nothing of Zenoh.  A tunnel is opened when the leader attaches
the agent's vehicle and closed once the bridge has no link to it any more (the vehicle
detached and cleared, the coordinator standing by or closing).
"""

from __future__ import annotations

import logging

import zenoh
from coalition_agent.keys import TUNNEL, Keys
from coalition_agent.tunnel import MavlinkTunnel

log = logging.getLogger("coalition_fleet.coordinator.tunnels")


class Tunnels:
    """One tunnel end per agent whose link is carried over Zenoh; used from the daemon's
    event thread only."""

    def __init__(self, keys: Keys) -> None:
        self.keys = keys
        self.session: zenoh.Session | None = None  # set once the daemon has opened one
        self.open: dict[str, MavlinkTunnel] = {}

    def endpoint(self, agent: str, advertised: str) -> str:
        """Where the bridge reaches `agent`'s vehicle: the advertised endpoint, or for
        "zenoh" the local end of the agent's tunnel (opened now if need be)."""
        if advertised != TUNNEL:
            return advertised
        t = self.open.get(agent)
        if t is None:
            if self.session is None:
                raise ValueError(f"agent {agent}'s MAVLink is carried over Zenoh: no session")
            t = MavlinkTunnel.ground(self.session, self.keys, agent)
            try:
                t.start()
            except zenoh.ZError as exc:  # the session is closing
                t.close()
                raise ValueError(f"agent {agent}'s MAVLink tunnel: {exc}") from None
            self.open[agent] = t
        return t.endpoint

    def sweep(self, linked: set[str]) -> None:
        """Close the tunnels the bridge no longer has a link to (`linked`: its endpoints)."""
        for agent, t in list(self.open.items()):
            if t.endpoint not in linked:
                del self.open[agent]
                t.close()

    def close(self) -> None:
        for t in self.open.values():
            t.close()
        self.open.clear()
