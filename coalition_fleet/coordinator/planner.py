"""When to plan, and what a plan tells whom: the settle rule, the debounce, the planning
budget, the search behind an improving plan, what each agent was sent, and resends.

Pure: `step(now, …)` looks at the fleet and the searches and returns commands (`Solve`,
`Publish`, `Mission`, `Explain`, `Cancel`); `SearchUpdate` events tell it what a search
holds.  The planning budget is a timer (`due`): a plan is made for the team as it was when
its search started, and published when the search ends or the budget is spent, whichever
comes first (the best allocation found so far; the search goes on, and a better one may
follow, `conclude`).  Events handled meanwhile change the fleet, never the plan under way;
agents lost meanwhile are left out of it where its allocation still fits the rest
(`planning.without`), and where it does not, the plan is dropped unpublished and the next
search starts from the team as it is.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from coalition_fleet.allocation.explain import explain
from coalition_fleet.allocation.solver import Allocation, Incumbent
from coalition_fleet.coordinator import planning, queries
from coalition_fleet.coordinator.commands import (
    Cancel,
    Command,
    Explain,
    Mission,
    Publish,
    PublishExplanation,
    Solve,
)
from coalition_fleet.coordinator.config import CoordinatorConfig
from coalition_fleet.coordinator.planning import Context, PlanRecord
from coalition_fleet.coordinator.state import FleetState


@dataclass
class Search:
    """A search the planner started, and what it holds so far (`SearchUpdate`)."""

    ticket: int
    context: Context
    started: float  # when it started (the shell's monotonic clock)
    deadline: float  # when its best allocation goes out if it has not ended
    reasons: list[str]  # why it was started
    resend: set[str]  # agents to tell again whatever the plan
    best: Incumbent | None = None
    result: Allocation | None = None
    error: BaseException | None = None
    published: Incumbent | None = None  # the improving plan's allocation, once published


@dataclass
class Planner:
    """The planning half of the core (module docstring)."""

    config: CoordinatorConfig
    record: PlanRecord = field(default_factory=PlanRecord)  # the last plan published
    solving: Search | None = None  # a search whose plan has not gone out yet
    pending: Search | None = None  # the search behind the last, improving plan
    sent: dict[str, planning.Sent] = field(default_factory=dict)  # agent → what it holds
    told: set[str] = field(default_factory=set)  # agents this leader has sent a plan to
    resend: set[str] = field(default_factory=set)  # agents to tell again
    published_tasks: dict | None = None
    plans_made: int = 0
    led_plans: int = 0  # plans published since this coordinator last took the lead
    led_at: float | None = None
    last_plan: float = float("-inf")
    stale: int = 0  # plans dropped because their team changed under their search
    _tickets: int = 0

    def held(self, aid: str) -> str | None:
        """The task `aid` was last told it holds (None: none, or never told)."""
        return self.sent.get(aid, (None,))[0]

    # ------------------------------------------------------------------ leadership
    def take_lead(self, now: float) -> None:
        self.led_at = now
        self.told, self.sent = set(), {}  # everyone hears this leader's plan
        self.led_plans = 0
        self.published_tasks = None

    def restamp(self, agents) -> None:
        """Every agent hears the new epoch once, idle ones too, and whoever joins later
        (after a healed split, robots come back one by one): none is left holding another
        coordinator's assignment."""
        self.resend |= set(agents)
        self.told.clear()

    def drop(self) -> list[Command]:
        """Stop every search (the team or the tasks changed, or we stood down)."""
        out = [Cancel(s.ticket) for s in (self.solving, self.pending) if s is not None]
        if self.solving is not None:
            self.resend |= self.solving.resend
        self.solving = self.pending = None
        return out

    # ------------------------------------------------------------------ searches
    def update(self, ticket: int, best: Incumbent | None, result: Allocation | None,
               error: BaseException | None) -> None:
        for s in (self.solving, self.pending):
            if s is not None and s.ticket == ticket:
                s.best, s.result, s.error = best or s.best, result, error

    def due(self, now: float, fleet: FleetState, leading: bool) -> float | None:
        """When `step` next has something to do unprompted (monotonic), or None."""
        due = []
        retry = fleet.next_retry()
        if retry is not None:
            due.append(retry)
        if not leading:
            return min(due, default=None)
        s, p = self.solving, self.pending
        if s is not None:
            if s.result is not None or s.error is not None:
                due.append(now)  # it ended: its plan goes out at once
            elif s.deadline > now or s.best is not None:  # its budget; once spent, its
                due.append(s.deadline)  # first incumbent (an event) decides
        elif fleet.reasons:
            at = self.last_plan + self.config.debounce_s
            if not self.settled(now, fleet):  # the quiet time if still to come, the bound
                quiet = fleet.last_arrival + self.config.settle_quiet_s
                bound = (self.led_at if self.led_at is not None else now) + \
                    self.config.settle_s
                at = max(at, min(quiet, bound) if quiet > now else bound)
            due.append(at)
        elif p is not None and (p.result is not None or p.error is not None):
            due.append(now)  # the search behind the improving plan ended: conclude
        return min(due, default=None)

    def settled(self, now: float, fleet: FleetState) -> bool:
        """A new leader's first plan waits (at most `settle_s`) until every agent present has
        advertised and none has come for `settle_quiet_s`, so it is made for the whole team
        and keeps agents where they are.  The quiet time matters after a restart with the
        embedded router: robots reconnect one by one, and each had advertised by the time
        the next came, so first plans covered 1-4 of 10-12 robots (issue 15)."""
        led_at = self.led_at if self.led_at is not None else now
        if self.led_plans or now >= led_at + self.config.settle_s:
            return True
        m = fleet.members
        if not m.alive:  # nobody yet: an empty first plan would end the wait for the fleet
            return False
        return now >= fleet.last_arrival + self.config.settle_quiet_s and \
            m.alive <= m.adverts.keys()

    def step(self, now: float, wall: float, fleet: FleetState, leading: bool,
             epoch: int) -> list[Command]:
        """Plan, publish or conclude, if it is time to (module docstring)."""
        if not leading:
            return self.drop()  # a standby publishes nothing
        s = self.solving
        if s is not None:
            if s.error is not None:
                self.solving = None
                raise s.error
            if s.result is not None:
                return self._first(s, s.result, s.result.status, now, wall, fleet, epoch)
            if now >= s.deadline and s.best is not None:
                return self._first(s, s.best, "improving", now, wall, fleet, epoch)
            return []
        if fleet.reasons:
            if now < self.last_plan + self.config.debounce_s or not self.settled(now, fleet):
                return []
            return self.drop() + self._start(now, wall, fleet, epoch)
        p = self.pending
        if p is not None and (p.result is not None or p.error is not None):
            return self._conclude(p, now, wall, fleet, epoch)
        return []

    def _start(self, now: float, wall: float, fleet: FleetState,
               epoch: int) -> list[Command]:
        """A search for the team as it is now (or, with nothing to allocate, the empty
        plan at once)."""
        why = fleet.take_reasons()
        m = fleet.members
        before = dict(self.record.assignments)
        if not self.led_plans:  # new leader: keep agents on what they say they hold
            before = {a: t for a, t in m.holds.items() if t is not None}
        resend, self.resend = self.resend | fleet.restarted, set()
        fleet.restarted = set()
        ctx = planning.context(m.planned(), fleet.active_tasks(), fleet.library, before,
                               self.config.objective)
        reason = "; ".join(why)
        if ctx.team is None or not ctx.tasks:
            after, msg = planning.empty(self.record.number + 1, reason, ctx)
            msg["solve_time_s"] = 0.0
            self.last_plan = now
            return self._publish(after, msg, resend | set(ctx.agents) - self.told, ctx, None,
                                 wall, fleet, epoch)
        self._tickets += 1
        self.solving = Search(self._tickets, ctx, now, now + self.config.planning_budget_s,
                              why, resend)
        return [Solve(self._tickets, ctx, self.config.time_limit_s)]

    def _present(self, ctx: Context, fleet: FleetState, X) -> Context | None:
        """`ctx` without the agents no longer available, if allocation X still fits the rest
        (planning.without); None if it does not."""
        gone = {aid for aid in ctx.agents if not fleet.members.available(aid)}
        return planning.without(ctx, gone, X)

    def _first(self, s: Search, a: Allocation | Incumbent, status: str, now: float,
               wall: float, fleet: FleetState, epoch: int) -> list[Command]:
        """The first plan of search `s`: final, or improving (the search goes on)."""
        self.solving = None
        self.last_plan = now
        ctx = self._present(s.context, fleet, a.X)
        if ctx is None:  # the team changed under the search beyond what its allocation fits
            self.stale += 1
            fleet.reasons[:0] = s.reasons  # asked for again, with what changed since
            self.resend |= s.resend
            return [Cancel(s.ticket)] if s.result is None else []
        reason = "; ".join(s.reasons)
        after, msg = planning.fill(self.record.number + 1, reason, ctx, a, status)
        msg["solve_time_s"] = now - s.started
        final = a if isinstance(a, Allocation) else None
        if final is None:
            s.context, s.published = ctx, a
            self.pending = s
        return self._publish(after, msg, s.resend | set(ctx.agents) - self.told, ctx, final,
                             wall, fleet, epoch)

    def _conclude(self, p: Search, now: float, wall: float, fleet: FleetState,
                  epoch: int) -> list[Command]:
        """The search behind an improving plan has ended: publish what it proved."""
        self.pending = None
        if p.error is not None:
            raise p.error
        a, shown = p.result, p.published
        final, status, moved = planning.settle(shown, a, self.config.improve_threshold)
        if moved:
            reason = f"improved: objective {shown.objective:.6g} → {a.objective:.6g} ({a.status})"
        elif a.objective is not None:
            reason = (f"search ended ({a.status}); the published allocation is kept "
                      f"(objective {shown.objective:.6g}, best {a.objective:.6g})")
        else:
            reason = f"search ended ({a.status}); the published allocation is kept"
        ctx = replace(p.context, before=dict(self.record.assignments))
        ctx = self._present(ctx, fleet, final.X)
        if ctx is None:  # agents lost since: the loss has asked for a new plan already
            self.stale += 1
            return []
        after, msg = planning.fill(self.record.number + 1, reason, ctx, final, status)
        msg["solve_time_s"] = a.solve_time_s
        return self._publish(after, msg, set(), ctx, final, wall, fleet, epoch)

    # ------------------------------------------------------------------ publishing
    def _publish(self, after: dict[str, str], msg: dict, resend: set[str], ctx: Context,
                 final: Allocation | None, wall: float, fleet: FleetState,
                 epoch: int) -> list[Command]:
        """The plan, then the assignments it changes (or that must be heard again), the
        coalitions and the task set; then each aerial unit's mission; the explanation
        follows from the explainer, never delaying any of them."""
        number = msg["plan"]
        self.sent, tell = planning.dispatch(self.sent, after, msg, resend)
        self.record = PlanRecord(number, after, msg, wall)
        where = fleet.sites()
        assignments = []
        for aid, held in tell.items():
            fleet.told(aid, held[0])
            assignments.append((aid, planning.assignment(epoch, number, aid, held,
                                                         where.get(held[0]))))
        tasks = queries.task_set(list(fleet.tasks), fleet.finished)
        changed = tasks != self.published_tasks  # the task set or a task's state changed
        self.published_tasks = tasks
        out: list[Command] = [Publish(self.record, tuple(assignments),
                                      tuple(msg.get("coalitions", [])),
                                      tasks if changed else None)]
        for aid, agent in fleet.members.registry.agents.items():
            if agent.mavlink:  # none: cleared; the bridge sends only what changed
                task = after.get(aid)
                out.append(Mission(aid, number, task, where.get(task) if task else None))
        if final is not None:
            out.append(Explain(number, self._explanation(ctx, final, fleet)))
        fleet.planned({c["task"]: tuple(c.get("members", ()))
                       for c in msg.get("coalitions", [])}, wall,
                      frozenset(t.name for t in ctx.tasks))
        self.told |= set(tell)
        self.plans_made += 1
        self.led_plans += 1
        fleet.note(f"plan {number}: {msg['status']}, {len(tell)} agents told", wall)
        return out

    def _explanation(self, ctx: Context, a: Allocation, fleet: FleetState):
        team = ctx.team
        if team is None:
            return lambda: {"summary": "no agents" if not ctx.agents else "no tasks"}
        alternatives = 24 if self.config.explain_alternatives else 0
        names, traits = [t.name for t in ctx.tasks], list(fleet.traits)
        priorities = [t.priority if t.weight is None else f"{t.priority}, weight {t.weight:g}"
                      for t in ctx.tasks]
        return lambda: explain(team.Q, team.N, ctx.Y, a, names, traits, list(team.species),
                               max_alternatives=alternatives, priorities=priorities,
                               **ctx.program())

    def explained(self, number: int, explanation: dict) -> list[Command]:
        """An explanation is ready: into the plan record, and on the bus."""
        if number != self.record.number:
            return []  # a newer plan has replaced it (its own explanation follows)
        r = self.record
        self.record = PlanRecord(r.number, r.assignments,
                                 dict(r.message or {}, explanation=explanation), r.at)
        return [PublishExplanation(self.record, {"schema": "explanation/1", "plan": number,
                                                 "explanation": explanation})]
