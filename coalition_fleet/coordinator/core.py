"""The coordinator's functional core: typed events in, typed commands out.

    for event in inbox:
        for command in core.handle(event, now, wall):
            shell.run(command)

`CoordinatorCore` holds the three pieces of state a coordinator has — the fleet
(`FleetState`), the planning (`Planner`) and the election (`Election`) — and routes each
event to them.  It has no Zenoh, no threads and no clock of its own: the shell passes the
time with each event (monotonic `now` for timers, `wall` for timestamps), and asks `due`
when to send the next `Tick`.  Tests drive it with a fake clock (tests/test_core.py); the
daemon drives it with the bus, and both run this same code.
"""

from __future__ import annotations

from collections.abc import Sequence

from coalition_fleet.allocation.model import StrategyLibrary
from coalition_fleet.coordinator import events as ev
from coalition_fleet.coordinator import planning, queries
from coalition_fleet.coordinator.commands import (
    Answer,
    Command,
    Lead,
    PublishBook,
    StandBy,
    Verify,
)
from coalition_fleet.coordinator.config import CoordinatorConfig
from coalition_fleet.coordinator.leadership import Election
from coalition_fleet.coordinator.membership import Membership
from coalition_fleet.coordinator.planner import Planner
from coalition_fleet.coordinator.state import FleetState, checked_tasks
from coalition_fleet.coordinator.task_book import TaskBook, parse_request
from coalition_fleet.fleets import TaskSpec
from coalition_fleet.protocol import Keys


class CoordinatorCore:
    """One fleet's coordinator, without its bus (module docstring)."""

    def __init__(self, fleet: str, tasks: Sequence[TaskSpec], library: StrategyLibrary,
                 config: CoordinatorConfig | None = None, *,
                 species: dict[str, dict[str, float]] | None = None,
                 election: Election | None = None) -> None:
        self.config = config or CoordinatorConfig()
        self.keys = Keys(fleet)
        self.fleet = FleetState(self.keys,
                                Membership.of(tuple(library.traits), self.config.grouping,
                                              species),
                                library, checked_tasks(tasks, library),
                                refusal_retry_s=self.config.refusal_retry_s)
        self.fleet.book = TaskBook.of(self.fleet.tasks)
        self.planner = Planner(self.config)
        self.election = election or Election()
        self.book_document: dict | None = None  # the task_book/1 last published or adopted
        self._book_sent = (-1, 0)  # (book version, seq) of the last published

    # ------------------------------------------------------------------ reading
    @property
    def leading(self) -> bool:
        return self.election.leading

    def due(self, now: float) -> float | None:
        """When the shell should next send `Tick` (monotonic), or None: no timer."""
        return self.planner.due(now, self.fleet, self.election.leading)

    def status(self, vehicles: dict, links: dict) -> dict:
        """coordinator/status, from this moment's state and the shell's vehicle links."""
        f, p = self.fleet, self.planner
        out = queries.status(self.keys.fleet, self.election, f.members, p.record, f.traits,
                             list(f.tasks), f.finished, vehicles, links, f.mission_errors,
                             f.rejections, p.plans_made, f.events)
        out["progress"] = planning.task_progress(p.record.assignments, f.progress)
        out["stale_plans"] = p.stale
        book = f.book  # every live task, then the latest ended ones
        out["task_book"] = [t.message() for t in (*book.tasks.values(),
                                                  *list(book.ended.values())[-50:])]
        return out

    # ------------------------------------------------------------------ handling
    def handle(self, event: ev.Event, now: float, wall: float) -> list[Command]:
        """The commands `event` calls for.  Planning happens on `Tick` only, which the shell
        sends when `due` says, so that a burst of events is planned for once, after it."""
        out = self._apply(event, now, wall)
        if not self.election.leading:  # a standby hears events but never plans
            del self.fleet.reasons[:-self.config.keep_reasons]
        if isinstance(event, ev.Tick):
            self.fleet.retry_refused(now, wall)
            out += self.planner.step(now, wall, self.fleet, self.election.leading,
                                     self.election.epoch)
        out += self.fleet.take_outbox()  # task states: after the plan they follow
        book = self._book()
        at = next((i for i, c in enumerate(out) if isinstance(c, Answer)), len(out))
        return out[:at] + book + out[at:]

    def _book(self) -> list[Command]:
        """The leader's task_book/1, when the book moved since it was last published (or
        this coordinator has just taken the lead): before any answer it backs."""
        version, seq = self._book_sent
        if not self.election.leading or self.fleet.book.version == version:
            return []
        seq += 1
        self.book_document = self.fleet.book.document(self.election.epoch, seq,
                                                      self.election.name)
        self._book_sent = (self.fleet.book.version, seq)
        self.fleet.book_seen = (self.election.epoch, seq)
        return [PublishBook(self.book_document)]

    def _apply(self, e: ev.Event, now: float, wall: float) -> list[Command]:
        f, p, el = self.fleet, self.planner, self.election
        lead, epoch = el.leading, el.epoch
        match e:
            case ev.Presence(agent, present):
                return f.presence(agent, present, lead, epoch, now, wall)
            case ev.Advertised(agent, message, payload):
                return f.advertised(agent, message, payload, lead, epoch, now, wall)
            case ev.Acked(agent, message):
                f.acked(agent, message, epoch, p.held(agent), wall)
                return []
            case ev.Reported(agent, message):
                bad = f.reported(agent, message, p.held(agent), wall, lead)
                return f.reject(bad[0], bad[1], agent, False, lead, epoch, now) if bad else []
            case ev.Rejected(key, reason, agent, advertisement, counted):
                return f.reject(key, reason, agent, advertisement, lead, epoch, now, counted)
            case ev.VehicleNews(event, vehicle):
                return f.vehicle(event, vehicle, p.held(event.agent), now, wall)
            case ev.VehicleUnreachable(agent, reason):
                return f.unreachable(agent, reason, lead, epoch, now)
            case ev.SearchUpdate(ticket, best, result, error):
                p.update(ticket, best, result, error)
                return []
            case ev.TasksChanged(tasks):
                f.set_tasks(tasks, wall)
                return []
            case ev.Explained(number, explanation):
                return p.explained(number, dict(explanation)) if lead else []
            case ev.Noted(text):
                f.note(text, wall)
                return []
            case ev.CandidateSeen(name, present):
                return self._candidate(name, present, now, wall)
            case ev.CandidateVerified(name, replier):
                el.verified(name, replier)
                return self._elect(name in el.candidates, now, wall)
            case ev.Started():
                f.note("coordinator started", wall)
                return self._elect(False, now, wall)
            case ev.Tick():
                return []
            case ev.TaskSubmitted(document, handle, requester):
                return self._answer(handle, lambda: f.submit(parse_request(document, f.traits),
                                                             now, wall, requester), "submit")
            case ev.BookHeard(document):
                if not el.leading and f.adopt(document, wall):  # the leader's is the book
                    self.book_document = dict(document)
                return []
            case ev.TaskCancelRequested(document, handle):
                return self._answer(handle, lambda: f.cancel(_name(document), wall), "cancel")
        raise TypeError(f"not a coordinator event: {e!r}")

    def _answer(self, handle, act, leaf: str) -> list[Command]:
        """A task query's answer: the task, or a one-line refusal (counted)."""
        try:
            return [Answer(handle, act())]
        except ValueError as exc:
            self.fleet.rejections.add(self.keys.coordinator(f"tasks/{leaf}"), str(exc))
            return [Answer(handle, None, str(exc))]

    # ------------------------------------------------------------------ leadership
    def _candidate(self, name: str, present: bool, now: float, wall: float) -> list[Command]:
        el = self.election
        out: list[Command] = []
        if el.seen(name, present, now_ns=int(wall * 1e9)):  # asked on a thread: one RTT
            if len(el.pending) > self.config.max_pending_candidates:
                el.verified(name, None)  # a flood of tokens: not worth asking
            else:
                out.append(Verify(name))
        return out + self._elect(present and name != el.name, now, wall)

    def _elect(self, joined: bool, now: float, wall: float) -> list[Command]:
        f, p = self.fleet, self.planner
        decision = self.election.decide(joined, now_ns=int(wall * 1e9))
        if decision == "lead":
            self._book_sent = (-1, self._book_sent[1])  # the new leader publishes its book
            p.take_lead(now)  # the quiet time counts from the last arrival heard: a standby
            # that heard the team arrive long ago plans at once (it waited 1 s more, issue 39)
            out: list[Command] = [Lead()] + f.vehicles(True)
            f.mark("leading the fleet", wall)
            return out
        if decision == "stand by":
            f.note("standing by: an older coordinator leads", wall)
            return p.drop() + [StandBy(tuple(f.members.registry.agents))]
        if decision == "re-stamp":
            p.restamp(f.members.registry.agents)
            f.mark("another coordinator appeared: assignments re-stamped", wall)
        return []


def _name(document) -> str:
    """The task a cancel request names."""
    if not isinstance(document, dict) or not isinstance(document.get("name"), str):
        raise ValueError('a cancel request is {"name": TASK}')
    return document["name"]
