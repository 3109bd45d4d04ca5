"""Everything the coordinator publishes, in order, through one session.

The `Outbox` owns the declared publishers (at most MAX_PUBLISHERS: robots that come and go
under new ids must not grow the table for ever) and the fan-out order of a plan: plan/1
first, then its assignments, its coalitions and the task set, so that a robot that hears
its assignment can already ask for the plan it belongs to.  Refusals go out on publishers
that are not kept (made-up ids must not grow the coordinator) and are dropped, not queued,
when the network is congested.  Called from the event thread only.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from collections import OrderedDict
from collections.abc import Mapping

import zenoh

from coalition_fleet.coordinator.commands import Publish
from coalition_fleet.coordinator.membership import MAX_AGENTS
from coalition_fleet.protocol import Keys, encode

log = logging.getLogger("coalition_fleet.coordinator")
# an assignment and a mission key per agent, and the fleet's own keys
MAX_PUBLISHERS = 2 * MAX_AGENTS + 1024
KEEP_PLANS = 64  # digests of the plans this coordinator sent, to know a plan is its own


class Outbox:
    """The coordinator's publishers (module docstring)."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.session = session
        self.keys = keys
        self._pubs: dict[str, zenoh.Publisher] = {}
        self.unsendable: dict[str, int] = {}  # message type → not sent: over its limit
        self._mine: OrderedDict[bytes, None] = OrderedDict()  # digests of plans sent
        self._mine_lock = threading.Lock()  # `mine` is asked from a Zenoh callback

    def mine(self, payload: bytes) -> bool:
        """Whether `payload` is a plan/1 this coordinator sent (one of its last KEEP_PLANS):
        a plan that is not, heard while it leads, is another leader's."""
        digest = hashlib.blake2b(payload, digest_size=16).digest()
        with self._mine_lock:
            return digest in self._mine

    def _encode(self, message: Mapping) -> bytes | None:
        """The message's bytes, or None (counted, one line logged) if it breaks its schema
        or its limit: a bug of ours, which must cost that one message, not the fan-out."""
        try:
            return encode(dict(message))
        except ValueError as exc:
            tag = str(message.get("schema"))
            self.unsendable[tag] = self.unsendable.get(tag, 0) + 1
            log.error("not sent, %s", exc)
            return None

    def put(self, key: str, message: Mapping) -> None:
        data = self._encode(message)
        if data is None:
            return
        if key == self.keys.plan:  # known as ours before it can come back
            with self._mine_lock:
                self._mine[hashlib.blake2b(data, digest_size=16).digest()] = None
                while len(self._mine) > KEEP_PLANS:
                    self._mine.popitem(last=False)
        p = self._pubs.get(key)
        try:
            if p is None:
                if len(self._pubs) >= MAX_PUBLISHERS:  # churn of ids: the oldest key goes
                    self._pubs.pop(next(iter(self._pubs))).undeclare()
                p = self._pubs[key] = self.session.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.BLOCK,
                    priority=zenoh.Priority.INTERACTIVE_HIGH)
            p.put(data)
        except zenoh.ZError as exc:  # closing
            log.debug("not published on %s: %s", key, exc)

    def plan(self, command: Publish) -> None:
        k = self.keys
        self.put(k.plan, command.record.message)
        for aid, message in command.assignments:
            self.put(k.agent(aid, "assignment"), message)
        for coalition in command.coalitions:
            self.put(k.task(coalition["task"]), coalition)
        if command.task_set is not None:
            self.put(k.task_set, command.task_set)

    def refusal(self, agent: str, message: Mapping, budget: int | None = None,
                key: str | None = None) -> int | None:
        """Put a refusal if its encoding fits in `budget` bytes (None: any), on the agent's
        key, or on `key`: the refusal key of the layout a robot spoke, for a robot of an
        older protocol or a wrong shard (versions.py); the bytes put, or None if it was not
        (over the budget, an id no key can carry, closing)."""
        data = self._encode(message)
        if data is None or budget is not None and len(data) > budget:
            return None
        try:
            self.session.put(key or self.keys.agent(agent, "refusal"), data,
                             congestion_control=zenoh.CongestionControl.DROP)
        except (zenoh.ZError, ValueError) as exc:  # closing; an id no key can carry
            log.debug("refusal to %s not sent: %s", agent, exc)
            return None
        return len(data)
