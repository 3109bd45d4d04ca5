"""Refusals a robot can see (issue 16, docs/protocol.md "Refusals").

A refused advertisement used to be counted in the coordinator's status and nowhere else: the
robot heard nothing and did not know it was off the team, or why.  The leader now answers a
refused advertisement with `refusal/1` on the robot's own key: the reason, and what an
advertisement must contain (the library's traits, the largest value accepted and, when the
coordinator's species are configured, the species it accepts).

A robot may re-advertise often (every 2 s by default, or in a flood), so refusals are
rationed per robot: at most one a second, and the same reason again only after REPEAT_S.
At most MAX_TRACKED robots are remembered (the oldest forgotten first), so memory stays
bounded whatever ids a hostile peer makes up.  And in total: at most TOTAL_PER_S a second
over all robots (bursts of TOTAL_BURST), since per-robot rationing does not bound a flood on
made-up ids: 50,000 one-byte advertisements on as many ids brought back 50,000 refusals, 159
times the bytes, and stalled the coordinator for 34-65 s (issue 39).  The shell bounds the
bytes too (daemon.py: refusals never send more than robots' keys brought in).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

from coalition_fleet.allocation.documents import one_line

REPEAT_S = 5.0  # the same reason is said again after this (the robot may have missed it)
MIN_GAP_S = 1.0  # and nothing is said to one robot more often than this
MAX_TRACKED = 10_000  # robots remembered (the most a coordinator admits)
TOTAL_PER_S = 20.0  # refusals a second over all robots ...
TOTAL_BURST = 50.0  # ... with bursts of this many (a fleet starting with a wrong library)


@dataclass
class Refusals:
    """Which refusals are due, per robot (see module docstring)."""

    repeat_s: float = REPEAT_S
    min_gap_s: float = MIN_GAP_S
    total_per_s: float = TOTAL_PER_S
    total_burst: float = TOTAL_BURST
    sent: int = 0  # refusals said (status: how many robots were told)
    over_budget: int = 0  # refusals due to a robot but beyond the total budget (not said)
    _last: OrderedDict[str, tuple[str, float]] = field(default_factory=OrderedDict)
    _tokens: float | None = None  # the total budget's bucket: its level ...
    _at: float = 0.0  # ... as of then

    def due(self, agent: str, reason: str, now: float) -> bool:
        """Whether to tell `agent` about `reason` now; if so, it counts as told."""
        last = self._last.get(agent)
        if last is not None:
            said, at = last
            if now < at + self.min_gap_s or (said == reason and now < at + self.repeat_s):
                return False
        level = self.total_burst if self._tokens is None else min(
            self.total_burst, self._tokens + max(0.0, now - self._at) * self.total_per_s)
        self._at = now
        if level < 1.0:  # not remembered as told: it is said once the budget allows
            self._tokens = level
            self.over_budget += 1
            return False
        self._tokens = level - 1.0
        self._last[agent] = (reason, now)
        self._last.move_to_end(agent)
        while len(self._last) > MAX_TRACKED:
            self._last.popitem(last=False)
        self.sent += 1
        return True

    def accepted(self, agent: str) -> None:
        """The robot's advertisement was taken: a later refusal is news again."""
        self._last.pop(agent, None)


def refusal_message(agent: str, epoch: int, reason: str, traits: tuple[str, ...],
                    max_trait: float, species: list[str] | None) -> dict:
    """The `refusal/1` message (schemas/refusal.schema.json)."""
    msg = {"schema": "refusal/1", "agent": agent, "epoch": int(epoch),
           "reason": one_line(reason), "traits": list(traits), "max_trait": float(max_trait)}
    if species is not None:
        msg["accepted_species"] = sorted(species)
    return msg
