"""Everything the coordinator publishes, in order, through one session.

The `Outbox` owns the declared publishers (at most MAX_PUBLISHERS: robots that come and go
under new ids must not grow the table for ever) and the fan-out order of a plan: plan/1
first, then its assignments, its coalitions and the task set, so that a robot that hears
its assignment can already ask for the plan it belongs to.  Refusals go out on publishers
that are not kept (made-up ids must not grow the coordinator) and are dropped, not queued,
when the network is congested.  Called from the event thread only.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping

import zenoh

from coalition_fleet.coordinator.commands import Publish
from coalition_fleet.coordinator.membership import MAX_AGENTS
from coalition_fleet.protocol import Keys, encode

log = logging.getLogger("coalition_fleet.coordinator")
# an assignment and a mission key per agent, and the fleet's own keys
MAX_PUBLISHERS = 2 * MAX_AGENTS + 1024


class Outbox:
    """The coordinator's publishers (module docstring)."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.session = session
        self.keys = keys
        self._pubs: dict[str, zenoh.Publisher] = {}

    def put(self, key: str, message: Mapping) -> None:
        p = self._pubs.get(key)
        try:
            if p is None:
                if len(self._pubs) >= MAX_PUBLISHERS:  # churn of ids: the oldest key goes
                    self._pubs.pop(next(iter(self._pubs))).undeclare()
                p = self._pubs[key] = self.session.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.BLOCK,
                    priority=zenoh.Priority.INTERACTIVE_HIGH)
            p.put(encode(dict(message)))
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

    def refusal(self, agent: str, message: Mapping, key: str | None = None) -> None:
        """refusal/1 on the agent's key, or on `key`: the refusal key of the layout a robot
        spoke, for a robot of an older protocol or a wrong shard (versions.py)."""
        try:
            self.session.put(key or self.keys.agent(agent, "refusal"), encode(dict(message)),
                             congestion_control=zenoh.CongestionControl.DROP)
        except (zenoh.ZError, ValueError) as exc:  # closing; an id no key can carry
            log.debug("refusal to %s not sent: %s", agent, exc)
