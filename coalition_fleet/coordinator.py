"""The coordinator daemon: live registry → team (Q, N) → exact allocation → assignments.

Wires the pure core (registry, solver, assign, explain) to the bus (Zenoh).  Every bus event
only marks the plan dirty; one planner thread re-plans, debounced, so bursts of joins and
losses cost one solve.  Key expressions and payloads: docs/protocol.md.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import zenoh

from .anytime import AnytimeSolve
from .assign import assign_agents
from .bridge import LOST_AFTER_S, MavlinkBridge, MissionEvent
from .documents import library_document
from .explain import explain
from .fleets import TaskSpec
from .model import StrategyLibrary
from .protocol import Keys, Rejections, decode, encode
from .registry import Agent, Registry
from .solver import FEAS_TOL, REL_GAP, Allocation, Incumbent

log = logging.getLogger("coalition_fleet.coordinator")
SOLVE_LIMIT_S = 10.0  # the most an ad-hoc solve query may take
SETTLE_S = 3.0  # a new leader waits at most this for every present agent to advertise
PLANNING_BUDGET_S = 0.25  # a plan goes out within this, the best found so far if not proved
IMPROVE_THRESHOLD = 0.01  # a later, better allocation moves robots only if it gains this much
REFUSAL_RETRY_S = 30.0  # a unit whose autopilot refused its mission is tried again after this


def router_config(listen: Sequence[str] = ("tcp/127.0.0.1:7447",),
                  connect: Sequence[str] = (), config_file: str | None = None) -> zenoh.Config:
    """The coordinator's session: by default an embedded router on `listen`, so nothing else
    has to run; `connect` joins other routers; a zenoh JSON5 file overrides everything."""
    if config_file:
        return zenoh.Config.from_file(config_file)
    c = zenoh.Config()
    c.insert_json5("mode", '"router"')
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("scouting/multicast/enabled", "false")
    return c


@dataclass
class PlanRecord:
    """What was last published."""

    number: int = 0
    assignments: dict[str, str] = field(default_factory=dict)  # agent → task
    message: dict | None = None
    at: float = 0.0


@dataclass
class _Context:
    """What a plan was made for: the team, its agents, the tasks and their strategies."""

    team: object
    members: dict
    tasks: list
    Y: list
    agents: list[str]
    before: dict[str, str]  # assignments to keep where the allocation allows


@dataclass
class _Pending:
    """An improving plan's search, still running, and the incumbent that was published."""

    job: AnytimeSolve
    context: _Context
    published: Incumbent


class Coordinator:
    """One fleet's coordinator (see module docstring)."""

    def __init__(self, fleet: str, tasks: Sequence[TaskSpec], library: StrategyLibrary,
                 config: zenoh.Config | None = None, *, grouping: str = "species",
                 debounce_s: float = 0.05, time_limit_s: float = 2.0,
                 planning_budget_s: float = PLANNING_BUDGET_S,
                 improve_threshold: float = IMPROVE_THRESHOLD,
                 explain_alternatives: bool = True,
                 mavlink_lost_after_s: float = LOST_AFTER_S,
                 refusal_retry_s: float = REFUSAL_RETRY_S,
                 settle_s: float = SETTLE_S) -> None:
        self.keys = Keys(fleet)
        names = {t.name for t in library.tasks}
        unknown = [t.name for t in tasks if t.name not in names]
        if unknown:
            raise ValueError(f"tasks {unknown} have no strategies in the library")
        self.tasks = list(tasks)
        self.library = library
        self.traits = tuple(library.traits)
        self.registry = Registry(self.traits, grouping)
        self.config = config or router_config()
        self.debounce_s = debounce_s
        self.time_limit_s = time_limit_s
        # anytime plans: the best allocation found within the budget goes out at once, a
        # better one found later (by more than the threshold, relative) replaces it
        self.planning_budget_s = planning_budget_s
        self.improve_threshold = improve_threshold
        self._pending: _Pending | None = None  # the search behind the last, improving plan
        self._solving: AnytimeSolve | None = None  # the newest search started
        self.explain_alternatives = explain_alternatives
        self.rejections = Rejections()
        self.plan = PlanRecord()
        self.alive: set[str] = set()
        self.adverts: dict[str, Agent] = {}
        self.released: set[str] = set()  # gave their assignment back; out until traits change
        self.finished: dict[str, str] = {}  # task → completed | failed (out of the task set)
        self.acks: dict[str, int] = {}  # agent → plan number it acknowledged
        self.events: list[tuple[float, str]] = []
        self._lock = threading.RLock()
        self._dirty = threading.Event()
        self._stop = threading.Event()
        self._why: list[str] = []
        self.session: zenoh.Session | None = None
        self.plans_made = 0
        self.adverts_seen = 0  # valid advertisements decoded (load measurements)
        self._last_advert: dict[str, bytes] = {}  # agent → its last accepted payload
        self._published_tasks: dict | None = None
        self.epoch = time.time_ns()  # orders our assignments after any earlier coordinator's
        # leadership: the oldest live candidate leads, the others stand by (docs/protocol.md)
        self.candidate = f"{self.epoch}-{os.getpid()}-{threading.get_ident() % 10**6}"
        self.candidates: set[str] = set()
        self.leading = False
        self.started_at = time.monotonic()
        self.led_at: float | None = None  # when this coordinator last took the lead
        self.settle_s = settle_s
        self._holds: dict[str, str | None] = {}  # agent → the task it says it holds
        self._queryables: list = []
        self._led_plans = 0  # plans published since this coordinator last took the lead
        self._sent: dict[str, tuple] = {}  # agent → (task, strategy, coalition, relaxed) sent
        self._told: set[str] = set()  # agents this coordinator has sent an assignment to
        self._resend: set[str] = set()  # agents to tell again (restarted processes)
        self._sessions: dict[str, str] = {}  # agent → its advertised session nonce
        # MAVLink: vehicles whose heartbeat stopped, and units whose autopilot refused or
        # never took their mission, are planned around (the latter until they restart,
        # change traits or their link comes back)
        self.bridge = MavlinkBridge(self._on_vehicle, lost_after_s=mavlink_lost_after_s)
        self.vehicle_lost: set[str] = set()
        self.mission_refused: dict[str, tuple[str, float]] = {}  # agent → (why, retry at)
        self.mission_errors = 0
        self.refusal_retry_s = refusal_retry_s

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> Coordinator:
        s = self.session = zenoh.open(self.config)
        k = self.keys
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._subs = [
            s.liveliness().declare_subscriber(k.agents("alive"), self._on_alive, history=True),
            s.declare_subscriber(k.agents("advertisement"), self._on_advert),
            s.declare_subscriber(k.agents("ack"), self._on_ack),
            s.declare_subscriber(k.agents("status"), self._on_status),
            s.liveliness().declare_subscriber(k.coordinator("candidate/*"), self._on_candidate,
                                              history=True),
        ]
        self._candidacy = s.liveliness().declare_token(
            k.coordinator(f"candidate/{self.candidate}"))
        self._token = s.liveliness().declare_token(k.coordinator("alive"))  # agents re-advertise
        self._planner = threading.Thread(target=self._plan_loop, daemon=True, name="planner")
        self._planner.start()
        # who else is standing, asked outright: the subscriber's history may come later,
        # and a younger coordinator must not lead (and publish) even for a moment
        for reply in s.liveliness().get(k.coordinator("candidate/*"), timeout=2.0):
            if reply.ok is not None:
                with self._lock:
                    self.candidates.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        self._mark("coordinator started")
        self._elect()
        return self

    # ------------------------------------------------------------------ leadership
    def _on_candidate(self, sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.candidates.add(name)
            else:
                self.candidates.discard(name)
        self._elect(joined=sample.kind == zenoh.SampleKind.PUT and name != self.candidate)

    @staticmethod
    def _seniority(name: str) -> tuple[int, str]:
        head, _, rest = name.partition("-")
        return (int(head) if head.isdigit() else 2**63, rest)

    def _elect(self, joined: bool = False) -> None:
        """Lead if we are the oldest live candidate, else stand by.  A leader that sees
        another candidate appear re-stamps every assignment with a fresh epoch, so after a
        healed split agents follow the one leader left, never a stale one."""
        with self._lock:
            if self.session is None or self._stop.is_set():
                return
            live = self.candidates | {self.candidate}
            lead = min(live, key=self._seniority) == self.candidate
            if lead and not self.leading:
                self._take_lead()
            elif not lead and self.leading:
                self._stand_by()
            elif lead and joined:
                self.epoch = max(time.time_ns(), self.epoch + 1)
                self._resend |= set(self.registry.agents)
                self._mark("another coordinator appeared: assignments re-stamped")

    def _take_lead(self) -> None:
        s, k = self.session, self.keys
        self.leading, self.led_at = True, time.monotonic()
        self.epoch = max(time.time_ns(), self.epoch + 1)
        self._told, self._sent = set(), {}  # everyone hears this leader's plan
        self._led_plans = 0
        self._published_tasks = None
        self._queryables = [s.declare_queryable(k.coordinator(leaf), handler) for leaf, handler in
                            (("status", self._q_status), ("plan", self._q_plan),
                             ("tasks", self._q_tasks), ("strategies", self._q_strategies),
                             ("solve", self._q_solve))]
        for agent in list(self.registry.agents.values()):
            self._attach_vehicle(agent)
        self._mark("leading the fleet")

    def _stand_by(self) -> None:
        self.leading = False
        for q in self._queryables:
            q.undeclare()
        self._queryables = []
        for aid in list(self.registry.agents):
            self.bridge.detach(aid, clear_first=False)  # one ground station per vehicle
        self._event("standing by: an older coordinator leads")
        log.warning("fleet %s: another coordinator leads; standing by", self.keys.fleet)

    def close(self) -> None:
        self._stop.set()
        self._dirty.set()
        job = self._solving
        if job is not None:  # a search still running stops at its next node
            job.cancel()
        if getattr(self, "_planner", None) is not None:
            self._planner.join(timeout=5)
        self.bridge.close()
        if self.session is not None:
            self.session.close()
            self.session = None

    def __enter__(self) -> Coordinator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ bus input
    def _reject(self, key, reason: str) -> None:
        with self._lock:
            self.rejections.add(str(key), reason)
        log.warning("rejected %s: %s", key, reason)

    def _event(self, text: str) -> None:
        with self._lock:
            self.events = (self.events + [(time.time(), text)])[-200:]

    def _mark(self, why: str) -> None:
        with self._lock:
            self._why.append(why)
            self._event(why)
        self._dirty.set()

    def _on_alive(self, sample) -> None:
        aid = self.keys.agent_id(sample.key_expr)
        if aid is None:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(aid)
                if aid in self.adverts:
                    self._admit(self.adverts[aid], f"agent {aid} joined")
            else:
                self.alive.discard(aid)
                self.acks.pop(aid, None)
                self._sessions.pop(aid, None)
                self.adverts.pop(aid, None)
                self._holds.pop(aid, None)
                self._last_advert.pop(aid, None)
                self.released.discard(aid)
                self.vehicle_lost.discard(aid)
                self.mission_refused.pop(aid, None)
                self.bridge.detach(aid)  # its mission is cleared if the vehicle still answers
                if self.registry.remove(aid):
                    self._mark(f"agent {aid} lost")

    def _admit(self, agent: Agent, why: str) -> None:
        try:
            changed = self.registry.upsert(agent)
        except ValueError as exc:
            self._reject(self.keys.agent(agent.id, "advertisement"), str(exc))
            return
        if changed:
            self.released.discard(agent.id)
            self.mission_refused.pop(agent.id, None)
            self._mark(why)
        self._attach_vehicle(agent)

    def _attach_vehicle(self, agent: Agent) -> None:
        if not self.leading:
            return  # only the leader talks to vehicles
        m = agent.mavlink
        if m is None:  # (no longer) a vehicle: nothing to wait for
            self.bridge.detach(agent.id)
            self.vehicle_lost.discard(agent.id)
            self.mission_refused.pop(agent.id, None)
            return
        try:
            self.bridge.attach(agent.id, m["system"], m["component"], m["endpoint"])
        except (ValueError, OSError) as exc:  # e.g. a host that does not resolve
            self._reject(self.keys.agent(agent.id, "advertisement"), str(exc))
            self.vehicle_lost.add(agent.id)  # it cannot be sent missions: plan around it

    def _on_advert(self, sample) -> None:
        key = sample.key_expr
        payload = sample.payload.to_bytes()
        aid = self.keys.agent_id(key)
        if self._last_advert.get(aid) == payload:  # the periodic repeat: already applied
            self.adverts_seen += 1
            return
        try:
            msg = decode(payload, "advertisement/1")
        except ValueError as exc:
            self._reject(key, str(exc))
            return
        self.adverts_seen += 1
        if msg["id"] != aid:
            self._reject(key, f"advertisement for {msg['id']!r} on {aid!r}'s key")
            return
        m = msg.get("mavlink")
        if m is not None:
            try:
                self.bridge.check(aid, m["system"], m["component"], m["endpoint"])
            except ValueError as exc:
                self._reject(key, str(exc))
                return
        agent = Agent(aid, msg["species"], {t: float(v) for t, v in msg["traits"].items()}, m)
        held = msg.get("holds")
        with self._lock:
            nonce = msg.get("session")
            if nonce is not None and self._sessions.get(aid, nonce) != nonce:
                self._resend.add(aid)  # the same id in a new process: tell it again
                self.mission_refused.pop(aid, None)
                self._mark(f"agent {aid} restarted")
            if nonce is not None:
                self._sessions[aid] = nonce
            known = aid in self.registry.agents
            self.adverts[aid] = agent
            self._holds[aid] = held.get("task") if held else None
            if aid in self.alive:
                self._admit(agent, f"agent {aid} {'changed traits' if known else 'joined'}")
            if aid in self.registry.agents and self.registry.agents[aid] == agent:
                self._last_advert[aid] = payload  # accepted: repeats of it can skip checks

    def _from_agent(self, sample, tag: str) -> tuple[str, dict] | None:
        """(agent id, message) of an agent's own message; None (rejected, counted) for a
        malformed one or one about another agent than the key's."""
        try:
            msg = decode(sample.payload.to_bytes(), tag)
        except ValueError as exc:
            self._reject(sample.key_expr, str(exc))
            return None
        aid = self.keys.agent_id(sample.key_expr)
        if msg["agent"] != aid:
            self._reject(sample.key_expr, f"{tag} for {msg['agent']!r} on {aid!r}'s key")
            return None
        return aid, msg

    def _on_ack(self, sample) -> None:
        got = self._from_agent(sample, "ack/1")
        if got is None:
            return
        aid, msg = got
        with self._lock:
            held = self._sent.get(aid, (None,))[0]
            if msg.get("task") != held:  # about an assignment since replaced: nothing to do
                log.debug("stale ack from %s for %r (holds %r)", aid, msg.get("task"), held)
                return
            if msg["state"] == "accepted":
                self.acks[aid] = msg["plan"]
            elif held is not None and aid not in self.released:
                self.released.add(aid)
                self._mark(f"agent {aid} released its assignment")

    def _on_status(self, sample) -> None:
        got = self._from_agent(sample, "task_status/1")
        if got is None:
            return
        aid, msg = got
        with self._lock:
            task = msg["task"]
            if task not in {t.name for t in self.tasks}:
                self._reject(sample.key_expr, f"status for unknown task {task!r}")
                return
            if self._sent.get(aid, (None,))[0] != task:
                if not self._available(aid):  # planned around: its news is stale, not bad
                    log.debug("status from %s, planned around, for %r", aid, task)
                    return
                self._reject(sample.key_expr, f"status for task {task!r}, which {aid!r} is "
                             "not assigned to")
                return
            if msg["state"] in ("completed", "failed") and task not in self.finished:
                self.finished[task] = msg["state"]
                self._mark(f"task {task} {msg['state']} (reported by {msg['agent']})")

    # ------------------------------------------------------------------ planning
    def _plan_loop(self) -> None:
        last = -np.inf
        while not self._stop.is_set():
            if not self._dirty.wait(self._retry_refused()):
                continue  # woken by a refusal's retry time: _retry_refused marks it
            if self._stop.is_set():
                return
            with self._lock:
                news = bool(self._why)
            if not news:  # woken by a search's end, not by the fleet
                self._dirty.clear()
                if not self.leading:  # stood down: a standby publishes nothing
                    self._drop_pending()
                elif self._pending is not None and self._pending.job.done:
                    try:  # the search behind an improving plan has ended
                        self._conclude()
                    except Exception:
                        log.exception("planning failed")
                continue
            self._drop_pending()  # the team or the tasks changed: that search is moot
            # An event after a quiet spell is planned at once; events that follow a plan
            # within `debounce_s` wait for the rest of that window, so a burst of joins or
            # losses costs one or two solves, not one per event.
            time.sleep(max(0.0, last + self.debounce_s - time.monotonic()))
            self._dirty.clear()
            if not self.leading:
                self._drop_pending()
                continue  # standing by: the registry follows the bus, nothing is published
            self._settle()
            try:
                self.replan()
            except Exception:  # a planning bug must not kill the daemon
                log.exception("planning failed")
            last = time.monotonic()

    def _settle(self) -> None:
        """A new leader's first plan waits (at most `settle_s`) until every agent present has
        advertised, so it is made for the whole team and keeps agents where they are."""
        if self._led_plans > 0:
            return
        deadline = (self.led_at or time.monotonic()) + self.settle_s
        while time.monotonic() < deadline and not self._stop.is_set():
            with self._lock:
                if self.alive <= set(self.adverts):
                    return
            time.sleep(0.01)

    def _available(self, aid: str) -> bool:
        return aid in self.alive and aid not in self.released and \
            aid not in self.vehicle_lost and aid not in self.mission_refused

    def _retry_refused(self) -> float | None:
        """Units whose mission was refused are tried again after REFUSAL_RETRY_S (a busy or
        not-yet-ready autopilot gets another chance; one that keeps refusing costs one
        attempt per period); returns the seconds to the next such retry."""
        now = time.monotonic()
        with self._lock:
            due = [a for a, (_, at) in self.mission_refused.items() if at <= now]
            for aid in due:
                del self.mission_refused[aid]
                self._mark(f"agent {aid}: trying its vehicle again after a refused mission")
            later = [at - now for _, at in self.mission_refused.values()]
        return min(later) if later else None

    def set_tasks(self, tasks: Sequence[TaskSpec]) -> None:
        """Replace the task set (e.g. TASKS.toml edited); tasks need library strategies."""
        names = {t.name for t in self.library.tasks}
        unknown = [t.name for t in tasks if t.name not in names]
        if unknown:
            raise ValueError(f"tasks {unknown} have no strategies in the library")
        with self._lock:
            old = [t.name for t in self.tasks]
            self.tasks = list(tasks)
            self.finished = {k: v for k, v in self.finished.items()
                             if k in {t.name for t in tasks}}
        if old != [t.name for t in tasks]:
            self._mark(f"task set changed: {', '.join(t.name for t in tasks)}")

    def active_tasks(self) -> list[TaskSpec]:
        return [t for t in self.tasks if t.name not in self.finished]

    def replan(self) -> dict:
        """Solve for the live team and publish what changed; returns the plan message."""
        with self._lock:
            why, self._why = self._why, []
            reg = self.registry.snapshot(a for a in self.registry.agents if self._available(a))
            before = dict(self.plan.assignments)
            if not self._led_plans:  # new leader: keep agents on what they say they hold
                before = {a: t for a, t in self._holds.items() if t is not None}
            sent_before = dict(self._sent)
            resend, self._resend = self._resend, set()
            number = self.plan.number + 1
            tasks = self.active_tasks()
        lib = {t.name: t for t in self.library.tasks}
        t0 = time.perf_counter()
        msg: dict = {"schema": "plan/1", "plan": number, "reason": "; ".join(why)[:2000]}
        if not reg.agents or not tasks:
            after: dict[str, str] = {}
            msg.update(status="empty", relaxed=False, objective=None, assignments={},
                       idle=sorted(reg.agents), coalitions=[],
                       explanation={"summary": "no agents" if not reg.agents else "no tasks"})
            explainer = None
        else:
            team, members = reg.team()
            Y = [lib[t.name].requirements for t in tasks]
            ctx = _Context(team, members, tasks, Y, list(reg.agents), before)
            job = AnytimeSolve(team.Q, team.N, Y, "auto", self.time_limit_s,
                               on_done=self._dirty.set)
            self._solving = job
            if self._stop.is_set():
                job.cancel()
            job.start()
            job.wait(self.planning_budget_s)
            if not job.done:  # at least one allocation to publish, unless there is none
                job.wait_first()
            if job.error is not None:
                raise job.error
            if job.done:
                after, explainer = self._fill(msg, ctx, job.result, job.result.status)
            else:  # the best so far goes out now; the search goes on (_conclude)
                inc = job.best
                after, explainer = self._fill(msg, ctx, inc, "improving")
                self._pending = _Pending(job, ctx, inc)
        msg["solve_time_s"] = time.perf_counter() - t0
        self._publish(number, sent_before, after, msg, resend | set(reg.agents) - self._told,
                      explainer)
        return msg

    def _fill(self, msg: dict, ctx: _Context, a: Allocation | Incumbent, status: str):
        """Complete a plan message from an allocation: (assignments, explainer or None).

        `a` is the search's final `Allocation` or an `Incumbent` published while it goes on;
        only a final one is explained (explaining re-solves alternatives).
        """
        team, tasks, Y = ctx.team, ctx.tasks, ctx.Y
        number = msg["plan"]
        after = assign_agents(a.X, [t.name for t in tasks], list(team.species), ctx.members,
                              ctx.before) if a.X is not None else {}
        coalitions = []
        for m, t in enumerate(tasks):
            members_m = sorted(x for x, task in after.items() if task == t.name)
            if a.X is not None:
                r = int(a.strategy[m])
                req, got = Y[m][r], a.X[m] @ team.Q
                scale = max(1.0, float(np.abs(team.Q).max()), float(np.abs(req).max()))
                coalitions.append({
                    "schema": "coalition/1", "plan": number, "task": t.name, "strategy": r,
                    "members": members_m,
                    "counts": {s: int(c) for s, c in zip(team.species, a.X[m]) if c},
                    "required": dict(zip(self.traits, map(float, req))),
                    "provided": dict(zip(self.traits, map(float, got))),
                    "relaxed": bool(a.relaxed),
                    "met": bool((got >= req - FEAS_TOL * scale).all())})
            else:
                coalitions.append({"schema": "coalition/1", "plan": number, "task": t.name,
                                   "strategy": None, "members": [], "relaxed": a.relaxed})
        final = isinstance(a, Allocation)
        explainer = None
        if final:
            def explainer(a=a, team=team, Y=Y, tasks=tasks):
                return explain(team.Q, team.N, Y, a, [t.name for t in tasks],
                               list(self.traits), list(team.species),
                               max_alternatives=24 if self.explain_alternatives else 0)
        else:
            msg["explanation"] = {"summary": "the best allocation found within the planning "
                                  "budget; the search goes on and a better plan may follow"}
        bound = a.bound if final and np.isfinite(a.bound) else None
        msg.update(status=status, relaxed=bool(a.relaxed), objective=a.objective,
                   optimal=final and a.status == "optimal", improving=not final,
                   bound=bound, gap=a.gap if final else None,
                   assignments=after, idle=sorted(set(ctx.agents) - set(after)),
                   coalitions=coalitions,
                   team={s: int(n) for s, n in zip(team.species, team.N)},
                   team_traits={s: [float(v) for v in q]
                                for s, q in zip(team.species, team.Q)},
                   traits=list(self.traits))
        return after, explainer

    def _drop_pending(self) -> None:
        if self._pending is not None:
            self._pending.job.cancel()
            self._pending = None

    def _conclude(self) -> None:
        """The search behind an improving plan has ended: publish what it proved.

        A better allocation moves robots only when it gains more than `improve_threshold`
        (relative) over the published one; otherwise the published allocation is kept and
        re-published as final, `optimal` if the proof covers it.
        """
        pending, self._pending = self._pending, None
        job, ctx, shown = pending.job, pending.context, pending.published
        if job.error is not None:
            raise job.error
        a = job.result
        with self._lock:
            number = self.plan.number + 1
            sent_before = dict(self._sent)
            ctx.before = dict(self.plan.assignments)
        gain = shown.objective - a.objective if a.X is not None else 0.0
        msg: dict = {"schema": "plan/1", "plan": number}
        if gain > self.improve_threshold * max(abs(shown.objective), 1e-12):
            msg["reason"] = (f"improved: objective {shown.objective:.6g} → {a.objective:.6g} "
                             f"({a.status})")
            after, explainer = self._fill(msg, ctx, a, a.status)
        else:
            kept = Allocation(a.status, shown.relaxed, shown.X, shown.strategy,
                              shown.objective, min(a.bound, shown.objective), a.nodes,
                              a.qp_solves, a.solve_time_s, list(a.notes))
            # "kept": a better allocation may exist, by less than the threshold (bound, gap)
            kept.status = "optimal" if kept.gap is not None and kept.gap <= REL_GAP else \
                "kept" if a.status == "optimal" else a.status
            msg["reason"] = (f"search ended ({a.status}); the published allocation is kept "
                             f"(objective {shown.objective:.6g}, best {a.objective:.6g})"
                             if a.objective is not None else
                             f"search ended ({a.status}); the published allocation is kept")
            after, explainer = self._fill(msg, ctx, kept, kept.status)
        msg["solve_time_s"] = a.solve_time_s
        self._publish(number, sent_before, after, msg, set(), explainer)

    def _pub(self, key: str) -> zenoh.Publisher:
        with self._lock:  # the planner and the MAVLink links both publish
            p = self._pubs.get(key)
            if p is None:
                p = self._pubs[key] = self.session.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.BLOCK,
                    priority=zenoh.Priority.INTERACTIVE_HIGH)
            return p

    def _publish(self, number: int, sent_before: dict[str, tuple], after: dict[str, str],
                 msg: dict, resend: set[str], explainer=None) -> None:
        """Send each agent whose assignment (task, strategy or coalition) changed, or who
        must hear it again (restarted agent, first plan of this coordinator), then the
        coalitions; only then explain the plan (which re-solves for the alternatives) and
        publish it; record it once it is out."""
        strategy = {c["task"]: c.get("strategy") for c in msg.get("coalitions", [])}
        members = {c["task"]: c.get("members", []) for c in msg.get("coalitions", [])}
        relaxed = bool(msg.get("relaxed"))
        sent = {}
        for aid in set(sent_before) | set(after) | resend:
            task = after.get(aid)
            sent[aid] = (task, strategy.get(task) if task else None,
                         tuple(members.get(task, [])) if task else (), relaxed if task else False)
        changed = sorted(a for a in sent if sent[a] != sent_before.get(a) or a in resend)
        with self._lock:  # before sending: acknowledgements can come back at once
            self._sent = {a: v for a, v in sent.items() if v[0] is not None}
        if self.session is not None:
            for aid in changed:
                task, strat, coalition, rel = sent[aid]
                self._pub(self.keys.agent(aid, "assignment")).put(encode({
                    "schema": "assignment/1", "epoch": self.epoch, "plan": number,
                    "agent": aid, "task": task, "strategy": strat,
                    "coalition": list(coalition), "relaxed": rel}))
            for c in msg.get("coalitions", []):
                self._pub(self.keys.task(c["task"])).put(encode(c))
        self._send_missions(number, after)
        if explainer is not None:
            msg["explanation"] = explainer()
        if self.session is not None:
            self._pub(self.keys.plan).put(encode(msg))
            tasks = self.task_set()
            if tasks != self._published_tasks:  # the task set or a task's state changed
                self._pub(self.keys.task_set).put(encode(tasks))
                self._published_tasks = tasks
        with self._lock:
            self.plan = PlanRecord(number, after, msg, time.time())
            self._told |= set(changed)
            self.plans_made += 1
            self._led_plans += 1
            self._event(f"plan {number}: {msg['status']}, {len(changed)} agents told")

    # ------------------------------------------------------------------ MAVLink
    def _send_missions(self, number: int, after: dict[str, str]) -> None:
        """Every aerial unit's mission for its task in this plan (none: cleared); the bridge
        sends only what changed."""
        where = {t.name: t.location for t in self.tasks}
        with self._lock:
            vehicles = [a for a, agent in self.registry.agents.items() if agent.mavlink]
        for aid in vehicles:
            task = after.get(aid)
            self.bridge.assign(aid, number, task, where.get(task) if task else None)

    def _on_vehicle(self, e: MissionEvent) -> None:
        """A vehicle's news (on its link's thread): on the bus, and into planning."""
        v = self.bridge.states().get(e.agent, {})
        msg = {"schema": "mission/1", "agent": e.agent, "state": e.kind, "plan": e.plan,
               "task": e.task, "seq": e.seq, "result": e.result, "detail": e.detail[:1024]}
        if v:
            msg.update(system=v["system"], component=v["component"])
        if self.session is not None:
            try:
                self._pub(self.keys.agent(e.agent, "mission")).put(encode(msg))
            except zenoh.ZError:  # closing
                return
        with self._lock:
            if e.agent not in self.registry.agents:
                return
            held = self._sent.get(e.agent, (None,))[0]
            if e.kind == "lost":
                log.warning("agent %s: MAVLink %s", e.agent, e.detail)
                if e.agent not in self.vehicle_lost:
                    self.vehicle_lost.add(e.agent)
                    self._mark(f"agent {e.agent}: vehicle lost ({e.detail})")
            elif e.kind == "online":  # a refusal stands until its retry time
                if e.agent in self.vehicle_lost:
                    self.vehicle_lost.discard(e.agent)
                    self._mark(f"agent {e.agent}: vehicle heartbeat back")
            elif e.kind in ("refused", "failed"):
                self.mission_errors += 1
                what = e.result or e.detail
                log.warning("agent %s: mission for %s %s: %s", e.agent, e.task, e.kind, what)
                text = f"agent {e.agent}: mission for {e.task or 'release'} {e.kind} ({what})"
                # a refused mission for the task it holds: plan around the unit
                if e.task is not None and e.task == held and e.agent not in self.mission_refused:
                    self.mission_refused[e.agent] = (f"mission for {e.task} {e.kind}: {what}",
                                                     time.monotonic() + self.refusal_retry_s)
                    self._mark(text)
                else:
                    self._event(text)
            elif e.kind in ("accepted", "cleared"):
                self._event(f"agent {e.agent}: mission {e.kind}"
                            + (f" for {e.task}" if e.task else ""))

    # ------------------------------------------------------------------ queries
    def team_snapshot(self) -> list[dict]:
        """The team plans are made for, as a demonstrations document's "species" (traits in
        library order): live agents, less released ones and units without a working
        vehicle."""
        with self._lock:
            reg = self.registry.snapshot(a for a in self.registry.agents if self._available(a))
            if not reg.agents:
                return []
            team, _ = reg.team()
        return [{"name": s, "count": int(n), "traits": [float(v) for v in q]}
                for s, n, q in zip(team.species, team.N, team.Q)]

    def status(self) -> dict:
        team = self.team_snapshot()
        with self._lock:
            return {"fleet": self.keys.fleet, "plan": self.plan.number,
                    "role": "leader" if self.leading else "standby", "epoch": self.epoch,
                    "coordinators": len(self.candidates | {self.candidate}),
                    "traits": list(self.traits), "tasks": [t.name for t in self.tasks],
                    "team": team,
                    "agents": sorted(self.registry.agents), "alive": sorted(self.alive),
                    "released": sorted(self.released), "finished": dict(self.finished),
                    "vehicles": self.bridge.states(),
                    "mavlink_links": self.bridge.link_stats(),
                    "vehicle_lost": sorted(self.vehicle_lost),
                    "mission_refused": {a: why for a, (why, _) in self.mission_refused.items()},
                    "mission_errors": self.mission_errors,
                    "acknowledged": {a: p for a, p in self.acks.items()},
                    "rejections": {"total": self.rejections.total,
                                   "by_reason": dict(self.rejections.counts),
                                   "recent": list(self.rejections.recent)},
                    "plans_made": self.plans_made,
                    "events": [{"t": t, "event": e} for t, e in self.events[-50:]]}

    def _reply(self, query, obj) -> None:
        query.reply(query.key_expr, json.dumps(obj, default=float).encode(),
                    encoding="application/json")

    def _q_status(self, query) -> None:
        self._reply(query, self.status())

    def _q_plan(self, query) -> None:
        self._reply(query, self.plan.message or {"plan": 0, "status": "none"})

    def task_set(self) -> dict:
        with self._lock:
            return {"schema": "task_set/1",
                    "tasks": [{"name": t.name, "location": dict(t.location),
                               "state": self.finished.get(t.name, "active")}
                              for t in self.tasks]}

    def _q_tasks(self, query) -> None:
        self._reply(query, self.task_set())

    def _q_strategies(self, query) -> None:
        self._reply(query, library_document(self.library))

    def _q_solve(self, query) -> None:
        from .solver import solve

        try:
            problem = json.loads(query.payload.to_bytes()) if query.payload is not None else None
            if isinstance(problem, dict):  # ad-hoc solves must not hold the planner up for long
                problem["time_limit_s"] = min(float(problem.get("time_limit_s", 10)),
                                              SOLVE_LIMIT_S)
            self._reply(query, solve(problem))
        except (ValueError, TypeError, RecursionError) as exc:
            reason = "nested too deeply" if isinstance(exc, RecursionError) else str(exc)
            self._reject(query.key_expr, reason)
            query.reply_err(reason.encode())
