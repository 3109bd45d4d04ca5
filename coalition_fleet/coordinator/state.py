"""The fleet as the coordinator knows it: membership, vehicles, the task book, rejections and
refusals.  Pure: events in, commands out, no Zenoh, no threads, no clock of its own.

`FleetState` owns `Membership` and is the only code that edits it.  Each handler returns the
commands the event calls for (a refusal, a vehicle to attach) and notes, in `reasons`, what
the next plan depends on; the planner takes those (`take_reasons`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from coalition_fleet.allocation.model import StrategyLibrary, TaskStrategies
from coalition_fleet.coordinator.commands import (
    Announce,
    Attach,
    Command,
    Detach,
    Refuse,
    TaskState,
)
from coalition_fleet.coordinator.membership import MAX_AGENTS, MAX_TRAIT, Agent, Membership
from coalition_fleet.coordinator.rates import Rates
from coalition_fleet.coordinator.refusals import Refusals, refusal_message
from coalition_fleet.coordinator.task_book import Task, TaskBook, TaskRequest
from coalition_fleet.fleets import TaskSpec
from coalition_fleet.mavlink.bridge import MissionEvent
from coalition_fleet.mavlink.mission import GCS_SYSTEM, TUNNEL, check_endpoint
from coalition_fleet.protocol import Keys, Rejections

MAX_SUBMITS_PER_S = 20.0  # task requests taken a second in all (a bucket of as many)
MAX_SUBMITS_PER_REQUESTER_S = 10.0  # ... and from one requester (the query key's)
MAX_EVENTS = 200  # timeline entries kept (status shows the last 50)
MAX_REMEMBERED = 2 * MAX_AGENTS + 1024  # agents' last tasks kept after they leave


def checked_tasks(tasks, library: StrategyLibrary) -> tuple[TaskSpec, ...]:
    """The task set, if every task has strategies in the library; else ValueError."""
    names = {t.name for t in library.tasks}
    unknown = [t.name for t in tasks if t.name not in names]
    if unknown:
        raise ValueError(f"tasks {unknown} have no strategies in the library")
    return tuple(tasks)


@dataclass
class FleetState:
    """Membership, vehicles, the task book and what was refused (module docstring)."""

    keys: Keys
    members: Membership
    library: StrategyLibrary
    tasks: tuple[TaskSpec, ...]
    refusal_retry_s: float = 30.0
    rejections: Rejections = field(default_factory=Rejections)
    refusals: Refusals = field(default_factory=Refusals)
    finished: dict[str, str] = field(default_factory=dict)  # task → completed | failed
    progress: dict[str, tuple[str, float]] = field(default_factory=dict)  # agent → (task, p)
    last_task: dict[str, str] = field(default_factory=dict)  # agent → task last told, kept
    events: list[tuple[float, str]] = field(default_factory=list)  # (wall time, text)
    reasons: list[str] = field(default_factory=list)  # what changed since the last plan
    outbox: list[Command] = field(default_factory=list)  # task states, for the core to send
    restarted: set[str] = field(default_factory=set)  # agents to tell again (new process)
    mission_errors: int = 0
    applied_adverts: int = 0  # advertisements taken (load measures)
    last_arrival: float = 0.0  # when an agent's presence last appeared
    book: TaskBook = field(default_factory=TaskBook)  # each task's life (task_book.py)
    rates: Rates = field(default_factory=lambda: Rates(MAX_SUBMITS_PER_REQUESTER_S,
                                                       MAX_SUBMITS_PER_S))
    book_seen: tuple[int, int] = (0, 0)  # (epoch, seq) of the newest task_book/1 adopted

    @property
    def traits(self) -> tuple[str, ...]:
        return tuple(self.library.traits)

    def active_tasks(self) -> list[TaskSpec]:
        """The tasks the allocator plans now: live ones, the book's first (task_book.py)."""
        live = [t for t in self.tasks if t.name not in self.finished]
        sizes = {t.name: len(t.requirements) for t in self.library.tasks}
        first = set(self.book.planned_first([t.name for t in live], sizes))
        return [t for t in live if t.name in first]

    def sites(self) -> dict[str, Mapping]:
        return {t.name: t.location for t in self.tasks}

    # ------------------------------------------------------------------ the timeline
    def note(self, text: str, wall: float) -> None:
        self.events = (self.events + [(wall, text)])[-MAX_EVENTS:]

    def mark(self, why: str, wall: float) -> None:
        """Something the plan depends on changed: plan again."""
        self.reasons.append(why)
        self.note(why, wall)

    def take_reasons(self) -> list[str]:
        why, self.reasons = self.reasons, []
        return why

    # ------------------------------------------------------------------ bad input
    def reject(self, key: str, reason: str, agent: str | None, advertisement: bool,
               leading: bool, epoch: int, now: float, counted: bool = False) -> list[Command]:
        """Count it (unless `counted` already); a refused advertisement is answered, rationed
        per robot."""
        if not counted:
            self.rejections.add(str(key), reason)
        if not (advertisement and agent is not None and leading and
                self.refusals.due(agent, reason, now)):
            return []
        reg = self.members.registry
        return [Refuse(agent, refusal_message(
            agent, epoch, reason, self.traits, MAX_TRAIT,
            sorted(reg.reference) if reg.configured else None))]

    # ------------------------------------------------------------------ presence
    def presence(self, aid: str, present: bool, leading: bool, epoch: int, now: float,
                 wall: float) -> list[Command]:
        m = self.members
        if present:
            self.last_arrival = now
            agent = m.appeared(aid)
            return self._admit(agent, f"agent {aid} joined", leading, epoch, now, wall) \
                if agent is not None else []
        if m.vanished(aid):
            self.mark(f"agent {aid} lost", wall)
        return [Detach(aid)]  # its mission is cleared if the vehicle still answers

    def _admit(self, agent: Agent, why: str, leading: bool, epoch: int, now: float,
               wall: float) -> list[Command]:
        m = self.members
        member = agent.id in m.registry.agents
        try:
            changed = m.admit(agent)
        except ValueError as exc:
            out = self.reject(self.keys.agent(agent.id, "advertisement"), str(exc),
                              agent.id, True, leading, epoch, now)
            if member:  # its changed traits no longer fit: it left the team
                self.mark(f"agent {agent.id} refused", wall)
            return out
        if changed:
            self.mark(why, wall)
        return self.vehicle_of(agent, leading)

    def vehicle_of(self, agent: Agent, leading: bool) -> list[Command]:
        """Only the leader talks to vehicles; an agent that is no longer aerial has none."""
        if not leading:
            return []
        m = agent.mavlink
        if m is None:
            self.members.vehicle_lost.discard(agent.id)
            self.members.mission_refused.pop(agent.id, None)
            return [Detach(agent.id)]
        return [Attach(agent.id, int(m["system"]), int(m["component"]), str(m["endpoint"]))]

    def vehicles(self, leading: bool) -> list[Command]:
        """Every admitted agent's vehicle (a new leader's first act)."""
        return [c for a in list(self.members.registry.agents.values())
                for c in self.vehicle_of(a, leading)]

    def unreachable(self, aid: str, reason: str, leading: bool, epoch: int,
                    now: float) -> list[Command]:
        out = self.reject(self.keys.agent(aid, "advertisement"), reason, aid, True, leading,
                          epoch, now)
        if aid in self.members.registry.agents:
            self.members.vehicle_lost.add(aid)  # it cannot be sent missions
        return out

    # ------------------------------------------------------------------ advertisements
    def advertised(self, aid: str, msg: Mapping, payload: bytes, leading: bool, epoch: int,
                   now: float, wall: float) -> list[Command]:
        """A valid advertisement (schema and identity checked by the shell's inbound)."""
        self.applied_adverts += 1
        m = self.members
        if m.repeat(aid, payload):  # the periodic repeat: already applied
            return []
        key = self.keys.agent(aid, "advertisement")
        mav = msg.get("mavlink")
        if mav is not None:
            problem = self._vehicle_problem(aid, mav)
            if problem:
                return self.reject(key, problem, aid, True, leading, epoch, now)
            mav = dict(mav, endpoint=check_endpoint(mav["endpoint"]))
        agent = Agent(aid, msg["species"], {t: float(v) for t, v in msg["traits"].items()},
                      mav)
        if m.restarted(aid, msg.get("session")):
            self.restarted.add(aid)  # the same id in a new process: tell it again
            self.mark(f"agent {aid} restarted", wall)
        known = aid in m.registry.agents
        held = msg.get("holds")
        m.advertised(agent, held.get("task") if held else None, now)
        out: list[Command] = []
        if aid in m.alive:
            out = self._admit(agent, f"agent {aid} {'changed traits' if known else 'joined'}",
                              leading, epoch, now, wall)
        if m.registry.agents.get(aid) == agent:
            m.last_advert[aid] = payload  # accepted: repeats of it can skip checks
            self.refusals.accepted(aid)
        return out

    def _vehicle_problem(self, aid: str, mav: Mapping) -> str | None:
        """Why `aid` cannot have this vehicle, or None: a bad endpoint, the ground
        station's system id, or a vehicle another admitted agent has (at one endpoint; a
        link over Zenoh is the agent's own, so any ids may repeat across tunnels)."""
        try:
            endpoint = check_endpoint(mav["endpoint"])
        except ValueError as exc:
            return str(exc)
        system, component = mav["system"], mav["component"]
        if system == GCS_SYSTEM:
            return f"MAVLink system id {system} is the ground station's"
        for other in self.members.registry.agents.values():
            o = other.mavlink
            if other.id != aid and o is not None and o["endpoint"] == endpoint != TUNNEL and \
                    (o["system"], o["component"]) == (system, component):
                return f"MAVLink vehicle {system}:{component} at {endpoint} is already " \
                       f"agent {other.id!r}"
        return None

    # ------------------------------------------------------------------ acks and status
    def acked(self, aid: str, msg: Mapping, epoch: int, held: str | None,
              wall: float) -> None:
        if msg.get("epoch", epoch) != epoch:
            return  # about an earlier coordinator's (or leader's) assignment
        if msg.get("task") != held:  # about an assignment since replaced: nothing to do
            return
        if msg["state"] == "accepted":
            self.members.acks[aid] = msg["plan"]
        elif held is not None and aid not in self.members.released:
            self.members.released.add(aid)
            self.mark(f"agent {aid} released its assignment", wall)

    def reported(self, aid: str, msg: Mapping, held: str | None, wall: float,
                 leading: bool = True) -> tuple[str, str] | None:
        """Apply a task_status/1; (key, reason) if it is to be rejected.  A standby holds
        no plan, so every report it hears is on the leader's: not bad input (it counted
        each as a rejection, some 4 a second beside the Robotarium team)."""
        task = msg["task"]
        key = self.keys.agent(aid, "status")
        if task not in {t.name for t in self.tasks}:
            return key, f"status for unknown task {task!r}"
        if held != task and not leading:
            return None
        if held != task:
            if not self.members.available(aid):  # planned around: stale news, not bad ...
                if not (msg["state"] in ("completed", "failed") and
                        self.last_task.get(aid) == task):
                    return None
                # ... except the last word of a robot that finished its task and left: the
                # report and the robot's leaving race, and its leaving may come first
            else:
                return key, f"status for task {task!r}, which {aid!r} is not assigned to"
        if msg.get("progress") is not None:
            self.progress[aid] = (task, float(msg["progress"]))
        if msg["state"] in ("completed", "failed") and task not in self.finished:
            self.finished[task] = msg["state"]
            self.mark(f"task {task} {msg['state']} (reported by {aid})", wall)
            ended = self.book.end(task, msg["state"], f"reported by {aid}", wall)
            if ended is not None:
                self.outbox.append(TaskState(ended.message()))
        return None

    def told(self, aid: str, task: str | None) -> None:
        """An agent was told it holds `task`: what it reported before is for another."""
        self.progress.pop(aid, None)
        if task is not None:
            self.last_task.pop(aid, None)  # newest last, so the oldest go first
            self.last_task[aid] = task
            if len(self.last_task) > MAX_REMEMBERED:  # ids churning: bounded
                self.last_task.pop(next(iter(self.last_task)))
        elif self.members.available(aid):  # released while here: it holds nothing
            self.last_task.pop(aid, None)

    # ------------------------------------------------------------------ vehicles
    def vehicle(self, e: MissionEvent, vehicle: Mapping, held: str | None, now: float,
                wall: float) -> list[Command]:
        """A vehicle's news: on the bus, and into planning."""
        msg = {"schema": "mission/1", "agent": e.agent, "state": e.kind, "plan": e.plan,
               "task": e.task, "seq": e.seq, "result": e.result, "detail": e.detail[:1024]}
        if vehicle:
            msg.update(system=vehicle["system"], component=vehicle["component"])
        out: list[Command] = [Announce(e.agent, msg)]
        m = self.members
        if e.agent not in m.registry.agents:
            return out
        if e.kind == "lost":
            if e.agent not in m.vehicle_lost:
                m.vehicle_lost.add(e.agent)
                self.mark(f"agent {e.agent}: vehicle lost ({e.detail})", wall)
        elif e.kind == "online":  # a refusal stands until its retry time
            if e.agent in m.vehicle_lost:
                m.vehicle_lost.discard(e.agent)
                self.mark(f"agent {e.agent}: vehicle heartbeat back", wall)
        elif e.kind in ("refused", "failed"):
            self.mission_errors += 1
            what = e.result or e.detail
            text = f"agent {e.agent}: mission for {e.task or 'release'} {e.kind} ({what})"
            # a refused mission for the task it holds: plan around the unit
            if e.task is not None and e.task == held and e.agent not in m.mission_refused:
                m.mission_refused[e.agent] = (f"mission for {e.task} {e.kind}: {what}",
                                              now + self.refusal_retry_s)
                self.mark(text, wall)
            else:
                self.note(text, wall)
        elif e.kind in ("accepted", "cleared"):
            self.note(f"agent {e.agent}: mission {e.kind}"
                      + (f" for {e.task}" if e.task else ""), wall)
        return out

    def retry_refused(self, now: float, wall: float) -> None:
        """Units whose mission was refused are tried again after `refusal_retry_s` (a busy
        or not-yet-ready autopilot gets another chance; one that keeps refusing costs one
        attempt per period)."""
        refused = self.members.mission_refused
        for aid in [a for a, (_, at) in refused.items() if at <= now]:
            del refused[aid]
            self.mark(f"agent {aid}: trying its vehicle again after a refused mission", wall)

    def next_retry(self) -> float | None:
        return min((at for _, at in self.members.mission_refused.values()), default=None)

    # ------------------------------------------------------------------ the task book
    def set_tasks(self, tasks: tuple[TaskSpec, ...], wall: float) -> None:
        """The tasks file changed: its tasks are the new initial set; requested tasks stay."""
        old = [(t.name, t.priority, t.weight) for t in self.tasks]
        files = checked_tasks(tasks, self.library)
        names = {t.name for t in files}
        requested = tuple(t for t in self.tasks if t.name not in names and
                          getattr(self.book.tasks.get(t.name), "source", "") == "request")
        self.tasks = files + requested
        keep = names | {t.name for t in requested}
        self.finished = {k: v for k, v in self.finished.items() if k in keep}
        for ended in self.book.replace_file_tasks(files, wall):
            self.outbox.append(TaskState(ended.message()))
        if old != [(t.name, t.priority, t.weight) for t in self.tasks]:
            self.mark(f"task set changed: {', '.join(t.name for t in self.tasks)}", wall)

    # ------------------------------------------------------------------ the task service
    def submit(self, req: TaskRequest, now: float, wall: float, requester: str = "") -> dict:
        """A task request: the accepted task (new, or the one this request id made before);
        ValueError (one line) if refused (rates.py: per requester and in all)."""
        busy = self.rates.refusal(requester, now)
        if busy is not None:
            raise ValueError(busy)
        task, new = self.book.submit(req, self.library.task_names, wall, requester)
        if not new:
            return task.message()
        self._requested(task)
        self.finished.pop(req.name, None)
        self.mark(f"task {req.name} submitted ({req.priority})", wall)
        self.outbox.append(TaskState(task.message()))
        return task.message()

    def cancel(self, name: str, wall: float) -> dict:
        """Cancel a live task; ValueError (one line) if there is none of that name."""
        if name not in self.book.tasks:
            ended = self.book.ended.get(name)
            if ended is not None and ended.state == "cancelled":
                return ended.message()  # cancelled already: the same answer again
            raise ValueError(f"no live task {name!r}")
        ended = self.book.end(name, "cancelled", "cancelled on request", wall)
        self.tasks = tuple(t for t in self.tasks if t.name != name)
        self.finished.pop(name, None)
        self.mark(f"task {name} cancelled", wall)
        self.outbox.append(TaskState(ended.message()))
        return ended.message()

    def _requested(self, task) -> None:
        """A requested task joins the task set (its own strategies, if it brought any, in
        place of the library's)."""
        if task.strategies is not None:
            own = TaskStrategies(task.name, np.array(task.strategies, float))
            self.library = StrategyLibrary(
                self.library.traits,
                tuple(t for t in self.library.tasks if t.name != task.name) + (own,),
                self.library.info)
        self.tasks = tuple(t for t in self.tasks if t.name != task.name) + \
            (TaskSpec(task.name, dict(task.location or {}), task.priority, task.weight),)

    def planned(self, coalitions: Mapping[str, tuple[str, ...]], wall: float,
                planned: frozenset[str] | None = None) -> None:
        """A plan went out: each live task is active or queued (task_state/1 on change);
        `planned`: the tasks that plan was made for (the others waited their turn)."""
        waiting = frozenset() if planned is None else frozenset(self.book.tasks) - planned
        for task in self.book.planned(coalitions, wall, waiting):
            self.outbox.append(TaskState(task.message()))

    # ------------------------------------------------------------------ durable tasks
    def adopt(self, doc: Mapping, wall: float) -> bool:
        """Another coordinator's `task_book/1`, newer than any adopted: its book becomes
        ours (a standby keeps the leader's; a restarted coordinator recovers it).  The
        tasks file's tasks stay this coordinator's own; requested tasks come from the copy,
        with their strategies.  True if adopted."""
        stamp = (int(doc["epoch"]), int(doc["seq"]))
        if stamp <= self.book_seen:
            return False
        copy = TaskBook.from_document(doc)
        files = {t.name for t in self.tasks if getattr(self.book.tasks.get(t.name), "source",
                                                       "file") == "file"}
        for name in [n for n, t in copy.tasks.items() if t.source == "file" and n not in files]:
            del copy.tasks[name]  # another tasks file's: not ours to plan
        for name in files:  # a file task keeps its place; its life is the copy's if known
            if name not in copy.tasks and name not in copy.ended:
                copy.tasks[name] = self.book.tasks.get(name) or Task(name, "file")
        file_specs = tuple(t for t in self.tasks if t.name in files)
        self.book, self.book_seen = copy, stamp
        self.tasks = file_specs
        for task in copy.tasks.values():
            if task.source == "request":
                self._requested(task)
        for name, task in copy.ended.items():
            if task.state in ("completed", "failed") and name in files:
                self.finished[name] = task.state
        self.note(f"task book adopted from {str(doc['coordinator'])[:80]} "
                  f"({len(copy.tasks)} live tasks)", wall)
        return True

    def take_outbox(self) -> list[Command]:
        out, self.outbox = self.outbox, []
        return out

