"""How much bus input each robot may have the coordinator take: token buckets per key
identity, and one shared by every id that is not present (issue 39).

A robot holds the credential for its own keys only, but on those it may put as fast as the
link goes: one robot flooding its own `status` key grew the coordinator by 1.9 GiB in 20 s
and held its status query off for seconds.  The router drops an agent's messages beyond a
rate (docs/security.md, `downsampling`) where access control is on; the coordinator rations
them too, in every mode, before anything is queued or decoded:

- a present robot (its liveliness token is up) gets a bucket of its own, in messages and in
  bytes: `PER_ROBOT_RATE` a second with bursts of `PER_ROBOT_BURST`, and
  `PER_ROBOT_BYTES_S` with bursts of `PER_ROBOT_BURST_BYTES`;
- ids that are not present (a robot's advertisement may come before its token; made-up ids
  come only that way) share one bucket, `STRANGERS_RATE` and `STRANGERS_BYTES_S`, so that a
  million made-up ids cost what one flooder costs.

What a bucket refuses is dropped and counted by its leaf, never decoded.  A dropped
advertisement is made good by the robot's next repeat (every 2 s); an ack or a status a
robot sends within its ration always gets through.  Called from Zenoh's callback threads
(one lock); the table of buckets holds at most `MAX_TRACKED` robots, the least recent
forgotten first.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass

PER_ROBOT_RATE = 20.0  # messages a second, each robot (the SDK sends a few)
PER_ROBOT_BURST = 50.0
PER_ROBOT_BYTES_S = 256 * 1024  # bytes a second, each robot
PER_ROBOT_BURST_BYTES = 1024 * 1024  # sixteen messages at the 64 KiB limit
STRANGERS_RATE = 2_000.0  # messages a second from all ids without presence together
STRANGERS_BURST = 10_000.0  # a bulk join's advertisements before their tokens
STRANGERS_BYTES_S = 4 * 1024 * 1024
STRANGERS_BURST_BYTES = 16 * 1024 * 1024
MAX_TRACKED = 20_000  # robots with a bucket (present ones; twice the most admitted)


@dataclass
class Bucket:
    """A token bucket: `rate` tokens a second, at most `burst` saved up."""

    rate: float
    burst: float
    level: float
    at: float

    @classmethod
    def full(cls, rate: float, burst: float, now: float) -> Bucket:
        return cls(rate, burst, burst, now)

    def take(self, now: float, cost: float = 1.0) -> bool:
        """Spend `cost` tokens if there are that many (refilled up to `now` first)."""
        self.level = min(self.burst, self.level + max(0.0, now - self.at) * self.rate)
        self.at = now
        if self.level < cost:
            return False
        self.level -= cost
        return True


@dataclass(frozen=True)
class Ration:
    """One source's allowance: messages and bytes, each a rate and a burst."""

    rate: float
    burst: float
    bytes_s: float
    burst_bytes: float


ROBOT = Ration(PER_ROBOT_RATE, PER_ROBOT_BURST, PER_ROBOT_BYTES_S, PER_ROBOT_BURST_BYTES)
STRANGERS = Ration(STRANGERS_RATE, STRANGERS_BURST, STRANGERS_BYTES_S, STRANGERS_BURST_BYTES)


class Rations:
    """Per-robot and shared buckets, and the counts of what they refused (module
    docstring).  `present` is the set of ids whose token is up, kept by the event thread
    (reading it from another thread is safe: membership tests never raise)."""

    def __init__(self, present: set[str], robot: Ration = ROBOT,
                 strangers: Ration = STRANGERS, max_tracked: int = MAX_TRACKED) -> None:
        self.present, self.robot, self.max_tracked = present, robot, max_tracked
        self._lock = threading.Lock()
        self._robots: OrderedDict[str, tuple[Bucket, Bucket]] = OrderedDict()
        self._strangers: tuple[Bucket, Bucket] | None = None
        self._strangers_ration = strangers
        self.refused: dict[str, int] = {}  # "<leaf>" or "<leaf> (not present)" → count

    def _pair(self, r: Ration, now: float) -> tuple[Bucket, Bucket]:
        return Bucket.full(r.rate, r.burst, now), Bucket.full(r.bytes_s, r.burst_bytes, now)

    def allow(self, agent: str | None, leaf: str, size: int, now: float) -> bool:
        """Whether a message of `size` bytes on `agent`'s `leaf` key may be queued now;
        if not, it is counted."""
        with self._lock:
            if agent is not None and agent in self.present:
                pair = self._robots.get(agent)
                if pair is None:
                    pair = self._robots[agent] = self._pair(self.robot, now)
                    while len(self._robots) > self.max_tracked:
                        self._robots.popitem(last=False)
                else:
                    self._robots.move_to_end(agent)
                where = leaf
            else:
                if self._strangers is None:
                    self._strangers = self._pair(self._strangers_ration, now)
                pair, where = self._strangers, f"{leaf} (not present)"
            messages, data = pair
            data.take(now, 0.0)  # refilled up to now, nothing spent
            if data.level >= size and messages.take(now):
                data.level -= size
                return True
            self.refused[where] = self.refused.get(where, 0) + 1
            return False

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self.refused)
