"""The coordinator's Zenoh sessions: the main one (by default an embedded router) and the
client session it publishes and listens to robots on (`publishing_config`, which says why).
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import zenoh
from coalition_agent import client_config, load_config


def router_config(listen: Sequence[str] = ("tcp/127.0.0.1:7447",),
                  connect: Sequence[str] = (), config_file: str | None = None) -> zenoh.Config:
    """The coordinator's session: by default an embedded router on `listen`, so nothing else
    has to run; `connect` joins other routers; a zenoh JSON5 file overrides everything."""
    if config_file:
        return load_config(config_file)  # checked first: zenoh's parser can crash
    c = zenoh.Config()
    c.insert_json5("mode", '"router"')
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("scouting/multicast/enabled", "false")
    return c


def publishing_config(config: zenoh.Config) -> zenoh.Config | None:
    """A client configuration for the session the coordinator publishes on: connected to its
    own embedded router (its first plain TCP listen endpoint, over loopback), or, for a
    coordinator that is a client, to the routers it connects to.  None where that is not
    plain (a peer, no plain TCP endpoint, credentials, access control): the coordinator then
    publishes on its main session.

    Why a session of its own: a session that holds many liveliness tokens (the main one
    subscribes to every robot's) spends time in proportion to them on each new key it
    declares or puts on; under `agent/` that is every robot's assignment key.  Measured with
    5,000 robots: a publisher declared in 857 µs there, in 86 µs from a client of the same
    router; at 10,000 the first plan's 10,000 assignments took minutes (docs/reliability.md,
    "Ten thousand robots").  The same holds for each sample received on a key the session
    has not declared, so what robots send (advertisements, acknowledgements, status) is
    subscribed to on this session too, which also holds each present robot's keys
    (`workers.Landing`)."""
    try:
        mode = json.loads(config.get_json("mode"))
        endpoints = json.loads(config.get_json(
            "listen/endpoints" if mode == "router" else "connect/endpoints"))
        user = json.loads(config.get_json("transport/auth/usrpwd/user"))
        acl = json.loads(config.get_json("access_control/enabled"))
    except (zenoh.ZError, ValueError, TypeError):
        return None
    if mode not in ("router", "client") or user or acl or not isinstance(endpoints, list):
        return None
    plain = []
    for ep in endpoints:
        proto, _, address = str(ep).partition("/")
        host, _, port = address.rpartition(":")
        if proto != "tcp" or not port.isdigit() or port == "0" or "#" in ep or "?" in ep:
            continue
        plain.append(f"tcp/{ {'0.0.0.0': '127.0.0.1', '[::]': '[::1]'}.get(host, host)}:{port}")
    if not plain:
        return None
    # a router's own endpoint (one); a client's routers, as the coordinator connects to them
    out = client_config(plain[:1] if mode == "router" else plain)
    try:  # in the same Zenoh namespace, or what it publishes would reach no one of its own
        namespace = json.loads(config.get_json("namespace"))
    except (zenoh.ZError, ValueError, TypeError):
        namespace = None
    if namespace:
        out.insert_json5("namespace", json.dumps(namespace))
    return out


