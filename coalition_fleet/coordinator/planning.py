"""From the team, the tasks and the strategy library to a plan: pure, no bus.

A plan is the allocation in the fleet's words: which agent joins which task's coalition,
under which strategy, with what each coalition is required and given and what it is short
of (the one rule for "met", `coalition_fleet.allocation.requirements`).  The planner
(planner.py) uses the pieces (`context`, `fill`, `settle`, `dispatch`) to publish the best
allocation found within its planning budget first and a proven one later (docs/protocol.md,
"Anytime plans").
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from coalition_fleet.allocation.lexicographic import better
from coalition_fleet.allocation.model import StrategyLibrary, Team
from coalition_fleet.allocation.priorities import weights_and_must
from coalition_fleet.allocation.requirements import met, shortfall, tolerance
from coalition_fleet.allocation.solver import REL_GAP, Allocation, Incumbent
from coalition_fleet.coordinator.assign import assign_agents
from coalition_fleet.coordinator.membership import Registry
from coalition_fleet.fleets import TaskSpec
from coalition_fleet.protocol import MAX_LISTED

Sent = tuple[str | None, int | None, tuple[str, ...], bool]  # task, strategy, coalition, relaxed


@dataclass
class PlanRecord:
    """A published plan: its number, who does what, and the plan/1 message."""

    number: int = 0
    assignments: dict[str, str] = field(default_factory=dict)  # agent → task
    message: dict | None = None
    at: float = 0.0


@dataclass
class Context:
    """What a plan is made for: the team, its agents, the tasks and their strategies."""

    team: Team | None
    members: dict[str, list[str]]
    tasks: list[TaskSpec]
    Y: list[np.ndarray]
    agents: list[str]
    before: dict[str, str]  # assignments to keep where the allocation allows
    traits: tuple[str, ...]
    # the program (allocate's weights, must and objective), from the tasks' priorities and
    # the fleet's objective: None where they change nothing (the paper's program)
    weights: np.ndarray | None = None
    must: np.ndarray | None = None
    objective: str = "mismatch"

    def program(self) -> dict:
        """`allocate`'s weights, must and objective for this context."""
        return {"weights": self.weights, "must": self.must, "objective": self.objective}


def context(team: Registry, tasks: Sequence[TaskSpec], library: StrategyLibrary,
            before: dict[str, str], objective: str = "mismatch") -> Context:
    """The problem a plan solves: `team` is the registry of the agents to plan for; each
    task's priority (and weight) sets its weight and must flag (allocation/priorities.py)."""
    lib = {t.name: t for t in library.tasks}
    Y = [lib[t.name].requirements for t in tasks]
    weights, must = weights_and_must([t.priority for t in tasks], [t.weight for t in tasks])
    program = {"weights": weights, "must": must, "objective": objective}
    if not team.agents:
        return Context(None, {}, list(tasks), Y, [], dict(before), tuple(library.traits),
                       **program)
    q, members = team.team()
    return Context(q, members, list(tasks), Y, list(team.agents), dict(before),
                   tuple(library.traits), **program)


def without(ctx: Context, gone: set[str], X: np.ndarray | None) -> Context | None:
    """The context with the agents in `gone` left out (lost while its search ran), if the
    allocation X (tasks × species) still fits the agents that remain; else None.

    An allocation optimal for a team stays optimal for any smaller team that still holds
    it (the smaller team's allocations are a subset that contains it), and so do its
    feasibility and strict or relaxed verdict; so the plan can go out to the agents still
    present, with the team it names reduced, instead of assigning agents already gone.
    """
    if not gone or ctx.team is None or X is None:
        return ctx
    members = {s: [a for a in ids if a not in gone] for s, ids in ctx.members.items()}
    N = np.array([len(members.get(s, [])) for s in ctx.team.species], dtype=np.int64)
    if (X.sum(axis=0) > N).any():
        return None
    team = Team(ctx.team.species, ctx.team.traits, ctx.team.Q, N)
    return replace(ctx, team=team, members=members,
                   agents=[a for a in ctx.agents if a not in gone])


def empty(number: int, reason: str, ctx: Context) -> tuple[dict[str, str], dict]:
    """The plan when there is nothing to allocate: no agents or no tasks."""
    return {}, {"schema": "plan/1", "plan": number, "reason": reason[:2000], "status": "empty",
                "relaxed": False, "objective": None, "optimal": False, "improving": False,
                "bound": None, "gap": None, "assignments": {}, "idle": sorted(ctx.agents),
                "coalitions": [],
                "explanation": {"summary": "no agents" if not ctx.agents else "no tasks"}}


def coalition_message(number: int, task: str, members: Sequence[str], relaxed: bool, *,
                      traits: Sequence[str] = (), strategy: int | None = None,
                      counts: Mapping[str, int] | None = None,
                      required: np.ndarray | None = None, provided: np.ndarray | None = None,
                      tol: float | None = None) -> dict:
    """One task's coalition/1 message under plan `number`.

    Without a `strategy` the task has no coalition (nothing could be allocated).  With one,
    `required` and `provided` are per trait (in the order of `traits`) and `tol` is the
    plan's tolerance (`requirements.tolerance` of its problem), asked for rather than
    defaulted so that no caller judges by another.  The message carries `met` and each
    trait's `shortfall` by the one rule (`requirements.met`, `.shortfall`) so that its
    readers (the demo, the console) need no rule of their own: copies with their own
    tolerances disagreed with the plan at the tolerance's edge.
    """
    if strategy is None:
        return {"schema": "coalition/1", "plan": number, "task": task, "strategy": None,
                "members": list(members), "relaxed": bool(relaxed)}
    if required is None or provided is None or tol is None:
        raise ValueError("a coalition under a strategy needs required, provided and tol")
    req, got = np.asarray(required, float), np.asarray(provided, float)
    return {"schema": "coalition/1", "plan": number, "task": task, "strategy": int(strategy),
            "members": list(members), "counts": dict(counts or {}),
            "required": dict(zip(traits, map(float, req))),
            "provided": dict(zip(traits, map(float, got))),
            "shortfall": dict(zip(traits, map(float, shortfall(got, req, tol)))),
            "relaxed": bool(relaxed), "met": met(got, req, tol)}


def fill(number: int, reason: str, ctx: Context, a: Allocation | Incumbent,
         status: str) -> tuple[dict[str, str], dict]:
    """(agent → task, plan/1 message) for allocation `a`.

    `a` is a search's final `Allocation`, or an `Incumbent` published while the search goes
    on (then the plan says `improving`).  The explanation is not part of it: it follows in an
    explanation/1 message, so that it never delays an assignment.
    """
    team, tasks, Y = ctx.team, ctx.tasks, ctx.Y
    after = assign_agents(a.X, [t.name for t in tasks], list(team.species), ctx.members,
                          ctx.before) if a.X is not None else {}
    tol = tolerance(team.Q, Y)
    coalitions = []
    for m, t in enumerate(tasks):
        members = sorted(x for x, task in after.items() if task == t.name)
        if a.X is None:
            coalitions.append(coalition_message(number, t.name, [], a.relaxed))
            continue
        r = int(a.strategy[m])
        coalitions.append(coalition_message(
            number, t.name, members, a.relaxed, traits=ctx.traits, strategy=r,
            counts={s: int(c) for s, c in zip(team.species, a.X[m]) if c},
            required=Y[m][r], provided=a.X[m] @ team.Q, tol=tol))
    final = isinstance(a, Allocation)
    msg = {"schema": "plan/1", "plan": number, "reason": reason[:2000], "status": status,
           "relaxed": bool(a.relaxed), "objective": a.objective,
           "optimal": final and a.status == "optimal", "improving": not final,
           "bound": a.bound if final and np.isfinite(a.bound) else None,
           "gap": a.gap if final else None,
           "assignments": after, "idle": sorted(set(ctx.agents) - set(after)),
           "coalitions": coalitions,
           "team": {s: int(n) for s, n in zip(team.species, team.N)},
           "team_traits": {s: [float(v) for v in q] for s, q in zip(team.species, team.Q)},
           "traits": list(ctx.traits)}
    msg["explanation"] = {"summary": "explanation follows" if final else
                          "the best allocation found within the planning budget; the search "
                          "goes on and a better plan may follow"}
    return after, msg


def settle(shown: Incumbent, final: Allocation,
           threshold: float) -> tuple[Allocation, str, bool]:
    """The search behind an improving plan has ended: (allocation, status, moved).

    A better allocation moves robots only when it gains more than `threshold` (relative)
    over the published one; otherwise the published allocation is kept, `optimal` if the
    proof covers it and `kept` if a better one exists by less than the threshold.
    """
    if final.X is not None and (final.levels or shown.levels):  # lexicographic.py's
        if better(final, shown, threshold):
            return final, final.status, True
    else:
        gain = shown.objective - final.objective if final.X is not None else 0.0
        if gain > threshold * max(abs(shown.objective), 1e-12):
            return final, final.status, True
    kept = Allocation(final.status, shown.relaxed, shown.X, shown.strategy, shown.objective,
                      min(final.bound, shown.objective), final.nodes, final.qp_solves,
                      final.solve_time_s, list(final.notes))
    if len(shown.levels) == len(final.levels):
        kept.levels = [(n, v, min(b, v)) for (n, _, b), v in zip(final.levels, shown.levels)]
    kept.status = "optimal" if kept.gap is not None and kept.gap <= REL_GAP else \
        "kept" if final.status == "optimal" else final.status
    return kept, kept.status, False


def dispatch(sent_before: dict[str, Sent], after: dict[str, str], msg: dict,
             resend: set[str]) -> tuple[dict[str, Sent], dict[str, Sent]]:
    """(what each assigned agent holds under the plan `msg`, what to tell whom): those whose
    task, strategy, coalition or relaxation changed, and those in `resend`, are told."""
    strategy = {c["task"]: c.get("strategy") for c in msg.get("coalitions", [])}
    members = {c["task"]: c.get("members", []) for c in msg.get("coalitions", [])}
    relaxed = bool(msg.get("relaxed"))
    sent: dict[str, Sent] = {}
    for aid in set(sent_before) | set(after) | resend:
        task = after.get(aid)
        sent[aid] = (task, strategy.get(task) if task else None,
                     tuple(members.get(task, [])) if task else (), relaxed if task else False)
    tell = {a: sent[a] for a in sorted(sent) if sent[a] != sent_before.get(a) or a in resend}
    return {a: v for a, v in sent.items() if v[0] is not None}, tell


def assignment(epoch: int, number: int, agent: str, held: Sent,
               site: dict[str, float] | None = None) -> dict:
    """The assignment/1 message telling `agent` what it holds under plan `number`, with
    where its task is (`site`, the task's location) so that a robot can go there."""
    task, strategy, coalition, relaxed = held
    msg = {"schema": "assignment/1", "epoch": epoch, "plan": number, "agent": agent,
           "task": task, "strategy": strategy, "coalition": list(coalition[:MAX_LISTED]),
           "coalition_size": len(coalition), "relaxed": relaxed}  # all of it: coalition/1
    if task is not None and site:
        msg["site"] = dict(site)
    return msg


def task_progress(assigned: dict[str, str], reported: dict[str, tuple[str, float]]
                  ) -> dict[str, float]:
    """Each task's progress: the least its coalition's members report for it, given once
    every member has reported (robots report progress once on site, so a task whose
    coalition is still on its way has none)."""
    members: dict[str, list[str]] = {}
    for aid, task in assigned.items():
        members.setdefault(task, []).append(aid)
    out = {}
    for task, ids in members.items():
        got = [reported[a][1] for a in ids if a in reported and reported[a][0] == task]
        if len(got) == len(ids):
            out[task] = min(got)
    return out
