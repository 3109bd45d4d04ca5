"""A fake shell for the coordinator's core: a fake clock and synchronous, node-bounded
searches with the real solver (tests/test_core.py, tests/test_planning.py).

`Driver` plays the daemon: it keeps the clock, feeds events, sends `Tick`s when the core says
a timer is due, and runs each `Solve` with the real solver (node-bounded, so every run is the
same), reporting its incumbents and its end as `SearchUpdate`s when the test says time has
passed.  What the daemon publishes is what `Publish` commands say, so tests of it check the
plans robots get; `check` holds every published plan to the invariants.
"""

from __future__ import annotations

import msgpack

from coalition_fleet.allocation.solver import allocate
from coalition_fleet.coordinator import commands as cmd
from coalition_fleet.coordinator import events as ev
from coalition_fleet.coordinator.config import CoordinatorConfig
from coalition_fleet.coordinator.core import CoordinatorCore
from coalition_fleet.coordinator.leadership import Election
from support.fleet import FLEET, LIBRARY, TASKS

WALL0 = 1_800_000_000.0  # 2027: the wall clock the fake starts at (epochs are ns of it)
CONFIG = CoordinatorConfig(debounce_s=0.05, planning_budget_s=0.25, settle_s=3.0,
                           settle_quiet_s=1.0, improve_threshold=0.01)
ROBOTS = [(aid, sp) for aid, sp in FLEET.agents()]


def advert(aid: str, species, session: str = "s1", traits=None, **extra) -> ev.Advertised:
    msg = {"schema": "advertisement/1", "id": aid, "species": species.name,
           "traits": dict(traits or species.traits), "session": session, **extra}
    return ev.Advertised(aid, msg, msgpack.packb(msg))


class Driver:
    """The shell, played by the test: a fake clock and synchronous, node-bounded searches."""

    def __init__(self, config: CoordinatorConfig = CONFIG, node_limit: int = 400,
                 lead: bool = True, tasks=TASKS) -> None:
        self.t = 100.0
        self.core = CoordinatorCore("test", tasks, LIBRARY, config,
                                    election=Election(epoch=int(WALL0 * 1e9),
                                                      name=f"{int(WALL0 * 1e9)}-me-1"))
        self.node_limit = node_limit
        self.searches: dict[int, tuple[list, object]] = {}  # ticket → (incumbents, result)
        self.commands: list = []
        self.plans: list[cmd.Publish] = []
        if lead:
            self.feed(ev.Started())

    @property
    def wall(self) -> float:
        return WALL0 + self.t

    def feed(self, event) -> list:
        """One event, then a Tick if a timer is due now (as the shell does when its inbox is
        empty)."""
        out = self._feed(event)
        due = self.core.due(self.t)
        if not isinstance(event, ev.Tick) and due is not None and due <= self.t:
            out += self._feed(ev.Tick())
        return out

    def _feed(self, event) -> list:
        out = self.core.handle(event, self.t, self.wall)
        for c in out:
            self.commands.append(c)
            if isinstance(c, cmd.Publish):
                self.check(c)
                self.plans.append(c)
            elif isinstance(c, cmd.Solve):
                incumbents: list = []
                ctx = c.context
                result = allocate(ctx.team.Q, ctx.team.N, ctx.Y, "auto", None,
                                  self.node_limit, on_incumbent=incumbents.append,
                                  **ctx.program())
                self.searches[c.ticket] = (incumbents, result)
            elif isinstance(c, cmd.Cancel):
                self.searches.pop(c.ticket, None)
        return out

    def check(self, p: cmd.Publish) -> None:
        """The invariants every published plan keeps."""
        msg = p.record.message
        members = [a for co in msg["coalitions"] for a in co.get("members", [])]
        assert len(members) == len(set(members)), "a robot in two coalitions"
        available = {a for a in self.core.fleet.members.registry.agents
                     if self.core.fleet.members.available(a)}
        assert set(msg["assignments"]) <= available, "a plan names an absent robot"
        assert not self.plans or p.record.number > self.plans[-1].record.number

    def advance(self, seconds: float) -> None:
        """Time passes: every timer due meanwhile fires, in order."""
        end = self.t + seconds
        for _ in range(10_000):
            due = self.core.due(self.t)
            if due is None or due > end:
                break
            self.t = max(self.t, due)
            self._feed(ev.Tick())
        self.t = end

    def search(self, ticket: int | None = None, first_only: bool = False) -> None:
        """A search reports: its first incumbent only, or its end."""
        ticket = ticket if ticket is not None else max(self.searches)
        incumbents, result = self.searches[ticket]
        if first_only:
            self.feed(ev.SearchUpdate(ticket, incumbents[0], None))
        else:
            del self.searches[ticket]
            self.feed(ev.SearchUpdate(ticket, incumbents[-1] if incumbents else None,
                                      result))

    def settle(self) -> None:
        """Let the core run until nothing is pending: every search ends at once."""
        for _ in range(50):
            self.advance(5.0)
            if not self.searches:
                quiet = not self.core.fleet.reasons or not self.core.leading
                if quiet and self.core.planner.solving is None:
                    return
                continue
            self.search()
        raise AssertionError("the core never settled")

    def join(self, robots=ROBOTS) -> None:
        for aid, sp in robots:
            self.feed(ev.Presence(aid, True))
            self.feed(advert(aid, sp))

    @property
    def last(self) -> dict:
        return self.plans[-1].record.message
