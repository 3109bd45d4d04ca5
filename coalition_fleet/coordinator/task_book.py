"""The task book: tasks as a live service (docs/protocol.md, "Tasks").

A task comes from TASKS.toml (the initial set) or from a request on `coordinator/tasks/submit`
(an operator's program, the console, `coalition-fleet task submit`).  Each has a life, in the
manner of Open-RMF's task states: `queued` (no coalition yet), `active` (a coalition holds
it), then `completed` or `failed` (a robot of its coalition said so) or `cancelled` (on
`coordinator/tasks/cancel`).  Every change of state is a `task_state/1` message.

Pure: requests are checked here (bounded before any work: sizes, counts, names, numbers),
and the book is plain state that the core edits; no Zenoh, no clock of its own (the core
passes the wall clock for the timestamps).  Requests are idempotent: the same request id
again gives the same task, not a second one.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

from coalition_fleet.allocation.documents import one_line
from coalition_fleet.allocation.limits import (
    MAX_STRATEGIES,
    MAX_TASKS,
    MAX_VALUE,
    MAX_WEIGHT,
    MIN_WEIGHT,
)
from coalition_fleet.allocation.priorities import PRIORITIES
from coalition_fleet.protocol import check_name

MAX_REQUEST_BYTES = 64 * 1024  # a submit or cancel query's payload, refused unread beyond
MAX_REQUEST_ID = 64  # characters of a request id
MAX_REQUESTS_KEPT = 10_000  # request ids remembered for idempotency (oldest forgotten)
MAX_ENDED_KEPT = 1_000  # ended tasks kept in the book (oldest forgotten)
# PRIORITIES: low, normal, high, must (allocation/priorities.py: weights 0.25, 1, 4, and
# must tasks met first); a request may also give its own `weight`
STATES = ("queued", "active", "completed", "failed", "cancelled")
ENDED = ("completed", "failed", "cancelled")
LOCATION = {"lat": (-90.0, 90.0), "lon": (-180.0, 180.0), "alt": (0.0, 10_000.0)}


@dataclass(frozen=True)
class TaskRequest:
    """A checked `task_request/1`: what an operator asks for."""

    request_id: str
    name: str
    strategies: tuple[tuple[float, ...], ...] | None  # None: the library's task `name`
    location: Mapping[str, float]
    priority: str = "normal"
    deadline: float | None = None  # wall-clock seconds (Unix time), informational
    weight: float | None = None  # replaces the priority's weight in the objective


@dataclass(frozen=True)
class Task:
    """One task's life."""

    name: str
    source: str  # "file" or "request"
    state: str = "queued"
    why: str = ""
    priority: str = "normal"
    request_id: str | None = None
    submitted: float | None = None  # wall-clock seconds
    started: float | None = None
    ended: float | None = None
    coalition: tuple[str, ...] = ()
    deadline: float | None = None
    weight: float | None = None  # an explicit weight, in place of the priority's

    def message(self) -> dict:
        """The `task_state/1` message (schemas/task-state.schema.json)."""
        return {"schema": "task_state/1", "task": self.name, "state": self.state,
                "why": self.why[:2000], "source": self.source, "priority": self.priority,
                "request_id": self.request_id, "submitted": self.submitted,
                "started": self.started, "ended": self.ended,
                "coalition": list(self.coalition), "deadline": self.deadline} | \
            ({} if self.weight is None else {"weight": self.weight})


def _number(value, what: str, lo: float, hi: float) -> float:
    if not isinstance(value, int | float) or isinstance(value, bool) or \
            not math.isfinite(float(value)) or not lo <= float(value) <= hi:
        raise ValueError(f"{what} must be a number in [{lo:g}, {hi:g}]")
    return float(value)


def parse_request(doc, traits: tuple[str, ...]) -> TaskRequest:
    """A `task_request/1` document → TaskRequest; ValueError (one line) if it is not one.
    Counts and sizes are checked before the content is walked."""
    if not isinstance(doc, Mapping):
        raise ValueError("a task request is a JSON object")
    unknown = set(doc) - {"schema", "request_id", "name", "strategies", "location",
                          "priority", "weight", "deadline"}
    if unknown:
        raise ValueError(f"a task request has no fields {sorted(unknown)[:5]}")
    if doc.get("schema", "task_request/1") != "task_request/1":
        raise ValueError("a task request's schema is task_request/1")
    rid = doc.get("request_id")
    if not isinstance(rid, str) or not 1 <= len(rid) <= MAX_REQUEST_ID:
        raise ValueError(f"request_id must be a string of 1 to {MAX_REQUEST_ID} characters")
    name = doc.get("name")
    if not isinstance(name, str):
        raise ValueError("name must be a string")
    check_name(name, "task name")
    strategies = doc.get("strategies")
    if strategies is not None:
        if not isinstance(strategies, list) or not 1 <= len(strategies) <= MAX_STRATEGIES:
            raise ValueError(f"strategies must be a list of 1 to {MAX_STRATEGIES} vectors")
        rows = []
        for r, row in enumerate(strategies):
            if not isinstance(row, list) or len(row) != len(traits):
                raise ValueError(f"strategy {r} must have one value per trait "
                                 f"({len(traits)}: {', '.join(traits)})")
            rows.append(tuple(_number(v, f"strategy {r}'s values", 0.0, MAX_VALUE)
                              for v in row))
        strategies = tuple(rows)
    location = doc.get("location", {})
    if not isinstance(location, Mapping) or set(location) - set(LOCATION):
        raise ValueError("location must be an object of lat, lon and alt")
    if location and not {"lat", "lon"} <= set(location):
        raise ValueError("location needs both lat and lon")
    location = {k: _number(v, f"location.{k}", *LOCATION[k]) for k, v in location.items()}
    priority = doc.get("priority", "normal")
    if priority not in PRIORITIES:
        raise ValueError(f"priority must be one of {', '.join(PRIORITIES)}")
    weight = doc.get("weight")
    if weight is not None:
        weight = _number(weight, "weight", MIN_WEIGHT, MAX_WEIGHT)
    deadline = doc.get("deadline")
    if deadline is not None:
        deadline = _number(deadline, "deadline", 0.0, 1e11)
    return TaskRequest(rid, name, strategies, location, priority, deadline, weight)


@dataclass
class TaskBook:
    """Every task's life, and the request ids already answered (module docstring)."""

    tasks: dict[str, Task] = field(default_factory=dict)  # live ones, by name
    ended: OrderedDict[str, Task] = field(default_factory=OrderedDict)  # newest last
    requests: OrderedDict[str, str] = field(default_factory=OrderedDict)  # id → task name

    @classmethod
    def of(cls, specs) -> TaskBook:
        """The initial set (TASKS.toml's TaskSpecs, or names): queued until a plan gives them
        a coalition."""
        return cls({n: Task(n, "file", priority=p, weight=w)
                    for n, p, w in map(_spec, specs)})

    def live(self) -> list[str]:
        return list(self.tasks)

    def find(self, name: str) -> Task | None:
        return self.tasks.get(name) or self.ended.get(name)

    def submit(self, req: TaskRequest, library_names, wall: float) -> tuple[Task, bool]:
        """(the task, whether it is new); ValueError (one line) if refused.  A request id
        seen before gives its task again, whatever its state now."""
        known = self.requests.get(req.request_id)
        if known is not None:
            task = self.find(known)
            if task is not None:
                return task, False
        if req.name in self.tasks:
            raise ValueError(one_line(f"task {req.name!r} exists already "
                                      f"({self.tasks[req.name].state})"))
        if len(self.tasks) >= MAX_TASKS:
            raise ValueError(f"at most {MAX_TASKS} tasks at once")
        if req.strategies is None and req.name not in library_names:
            raise ValueError(one_line(f"task {req.name!r} is not in the strategy library: "
                                      "give its strategies"))
        task = Task(req.name, "request", priority=req.priority, request_id=req.request_id,
                    submitted=wall, deadline=req.deadline, why="submitted", weight=req.weight)
        self.ended.pop(req.name, None)
        self.tasks[req.name] = task
        self.requests[req.request_id] = req.name
        while len(self.requests) > MAX_REQUESTS_KEPT:
            self.requests.popitem(last=False)
        return task, True

    def end(self, name: str, state: str, why: str, wall: float) -> Task | None:
        """The task ends (completed, failed, cancelled); None if it is not live."""
        task = self.tasks.pop(name, None)
        if task is None:
            return None
        task = replace(task, state=state, why=why, ended=wall, coalition=())
        self.ended[name] = task
        while len(self.ended) > MAX_ENDED_KEPT:
            self.ended.popitem(last=False)
        return task

    def planned(self, coalitions: Mapping[str, tuple[str, ...]], wall: float) -> list[Task]:
        """A plan went out: each live task is active (with its coalition) or queued.
        Returns the tasks whose state or coalition changed."""
        changed = []
        for name, task in list(self.tasks.items()):
            members = tuple(coalitions.get(name, ()))
            state = "active" if members else "queued"
            if (state, members) == (task.state, task.coalition):
                continue
            why = "a coalition holds it" if members else "no coalition in this plan"
            task = replace(task, state=state, coalition=members, why=why,
                           started=task.started if task.started is not None or not members
                           else wall)
            self.tasks[name] = task
            changed.append(task)
        return changed

    def replace_file_tasks(self, specs, wall: float) -> list[Task]:
        """TASKS.toml changed: its tasks (TaskSpecs, or names) are the new initial set
        (requested tasks stay; a file task's priority follows the file).  Returns the file's
        tasks that ended (cancelled: no longer in the file)."""
        specs = [_spec(s) for s in specs]
        names = {n for n, _, _ in specs}
        out = []
        for name in [n for n, t in self.tasks.items() if t.source == "file" and n not in names]:
            ended = self.end(name, "cancelled", "removed from the tasks file", wall)
            if ended is not None:
                out.append(ended)
        for name, priority, weight in specs:
            task = self.tasks.get(name)
            if task is None:
                self.ended.pop(name, None)
                self.tasks[name] = Task(name, "file", submitted=wall, priority=priority,
                                        weight=weight)
            elif task.source == "file":
                self.tasks[name] = replace(task, priority=priority, weight=weight)
        return out


def _spec(s) -> tuple[str, str, float | None]:
    """(name, priority, weight) of a TaskSpec, or of a bare name (normal, no weight)."""
    if isinstance(s, str):
        return s, "normal", None
    return s.name, s.priority, s.weight
