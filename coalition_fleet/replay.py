"""Replay a flight-recorder log onto the bus with its original timing.

By default only what the fleet said is replayed (presence, advertisements, acknowledgements,
task status, operator demonstrations), so a fresh coordinator can be rerun against a
recorded fleet; the recorded coordinator's own output (assignments, coalitions, plans) is
left out unless asked for.  Presence is replayed as real liveliness tokens, one per agent.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import msgpack
import zenoh

from .logs import read

FLEET_SIDE = ("presence/1", "advertisement/1", "ack/1", "task_status/1", "demonstration/1")


def replay(session: zenoh.Session, path, speed: float = 1.0,
           types: Sequence[str] = FLEET_SIDE, stop=None,
           topics: Sequence[str] | None = None) -> int:
    """Republish the log's messages of the given types (and, if given, only on keys that
    intersect one of the key expressions `topics`); returns how many were sent.

    `speed` scales time (2 = twice as fast; 0 = as fast as possible).  `stop()` may end it.
    Agents alive at the end of the log stay alive (their liveliness tokens belong to
    `session`) until the session closes, as the recorded fleet was still there.
    """
    patterns = [zenoh.KeyExpr(t) for t in topics] if topics else None
    if speed < 0:
        raise ValueError("speed must be ≥ 0")
    tokens = _TOKENS.setdefault(id(session), {})
    sent = 0
    t_wall = time.monotonic()
    t_log = None
    try:
        for m in read(path):
            if m.message_type not in types:
                continue
            if patterns and not any(p.intersects(zenoh.KeyExpr(m.topic)) for p in patterns):
                continue
            if t_log is None:
                t_log = m.log_time_ns
            if speed > 0:  # keep the recorded spacing
                due = t_wall + (m.log_time_ns - t_log) / 1e9 / speed
                while (now := time.monotonic()) < due:
                    if stop is not None and stop():
                        return sent
                    time.sleep(min(due - now, 0.05))
            if stop is not None and stop():
                return sent
            if m.message_type == "presence/1":
                if m.data["alive"] and m.topic not in tokens:
                    tokens[m.topic] = session.liveliness().declare_token(m.topic)
                elif not m.data["alive"] and m.topic in tokens:
                    tokens.pop(m.topic).undeclare()
            else:
                session.put(m.topic, msgpack.packb(m.data, use_bin_type=True))
            sent += 1
    finally:
        if stop is not None and stop():  # interrupted: the fleet leaves with us
            for t in tokens.values():
                t.undeclare()
            tokens.clear()
    return sent


# Liveliness tokens are undeclared when garbage-collected: keep them while their session is
# open (one replay per session at a time).
_TOKENS: dict[int, dict[str, zenoh.LivelinessToken]] = {}
