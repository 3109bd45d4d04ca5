"""Replay a flight-recorder log onto the bus with its original timing.

By default only what the fleet said is replayed (presence, advertisements, acknowledgements,
task status, operator demonstrations), so a fresh coordinator can be rerun against a
recorded fleet; the recorded coordinator's own output (assignments, coalitions, plans) is
left out unless asked for.  Presence is replayed as real liveliness tokens, one per agent.
The recorder's `foxglove.LocationFix` channels (the map) were derived from poses and task
sets, which replay themselves; they are never put on the bus.  Logs recorded before robots'
keys had shards (docs/protocol.md, "Keys") replay onto today's keys.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import zenoh
from coalition_agent.keys import relayout

from coalition_fleet.logs.reading import read
from coalition_fleet.protocol import MESSAGES, REGISTRY, encode

# what the fleet said that a coordinator plans from (`MessageType.replayed`)
FLEET_SIDE = tuple(t.tag for t in REGISTRY.values() if t.replayed)


class Replayer:
    """Replays logs into one session, holding the replayed agents' liveliness tokens.

    Agents alive at the end of a log stay alive (their tokens belong to this replayer) until
    `close()`, as the recorded fleet was still there.
    """

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.tokens: dict[str, zenoh.LivelinessToken] = {}

    def play(self, path, speed: float = 1.0, types: Sequence[str] = FLEET_SIDE, stop=None,
             topics: Sequence[str] | None = None) -> int:
        """Republish the log's messages of the given types (and, if given, only on keys
        that intersect one of the key expressions `topics`); returns how many were sent.

        `speed` scales time (2 = twice as fast; 0 = as fast as possible).  `stop()` may end
        it; the replayed agents then leave with it.
        """
        if speed < 0:
            raise ValueError("speed must be ≥ 0")
        derived = [t for t in types if t not in MESSAGES]
        if derived:  # LocationFix channels were made from poses and task sets: not the bus's
            raise ValueError(f"cannot replay {', '.join(derived)}: only bus message types "
                             f"replay ({', '.join(MESSAGES)})")
        patterns = [zenoh.KeyExpr(t) for t in topics] if topics else None
        sent = 0
        t_wall = time.monotonic()
        t_log = None
        try:
            for m in read(path):
                if m.message_type not in types:
                    continue
                topic = relayout(m.topic)
                if patterns and not any(p.intersects(zenoh.KeyExpr(topic)) for p in patterns):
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
                self._send(topic, m.message_type, m.data)
                sent += 1
        finally:
            if stop is not None and stop():  # interrupted: the fleet leaves with us
                self.close()
        return sent

    def _send(self, topic: str, tag: str, data: dict) -> None:
        if tag == "presence/1":
            if data["alive"] and topic not in self.tokens:
                self.tokens[topic] = self.session.liveliness().declare_token(topic)
            elif not data["alive"] and topic in self.tokens:
                self.tokens.pop(topic).undeclare()
        else:  # checked against its schema again, as anything we publish
            self.session.put(topic, encode(data))

    def close(self) -> None:
        """The replayed agents leave."""
        for t in self.tokens.values():
            t.undeclare()
        self.tokens.clear()
