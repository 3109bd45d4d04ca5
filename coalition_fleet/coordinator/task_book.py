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

The book holds more live tasks (MAX_LIVE_TASKS) than the allocator plans at once
(MAX_TASKS): `planned_first` says which are planned, by priority and then by age, and the
rest wait `queued`, as in a dispatcher's queue.  The book is also a document, `task_book/1`
(`document`, `from_document`): the leader publishes it on every change, and standbys, a
restarted coordinator and the recorder keep it (docs/protocol.md, "Durable tasks").
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

from coalition_fleet.allocation.documents import one_line
from coalition_fleet.allocation.limits import (
    MAX_STRATEGIES,
    MAX_STRATEGIES_TOTAL,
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
MAX_LIVE_TASKS = 256  # live tasks in the book; the allocator plans MAX_TASKS of them at once
MAX_ENDED_COPIED = 100  # ended tasks in the book's document (the newest)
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
    strategies: tuple[tuple[float, ...], ...] | None = None  # a request's own; None: library's
    location: Mapping[str, float] | None = None  # a request's site
    requester: str = ""  # the key's requester (docs/protocol.md, "Tasks"); "" for the file

    def message(self) -> dict:
        """The `task_state/1` message (schemas/task-state.schema.json)."""
        return {"schema": "task_state/1", "task": self.name, "state": self.state,
                "why": self.why[:2000], "source": self.source, "priority": self.priority,
                "request_id": self.request_id, "submitted": self.submitted,
                "started": self.started, "ended": self.ended,
                "coalition": list(self.coalition), "deadline": self.deadline} | \
            ({} if self.weight is None else {"weight": self.weight})

    def copy(self) -> dict:
        """The task as the book's document holds it: its state and what it was asked with."""
        out = self.message()
        del out["schema"]
        out.update(strategies=[list(r) for r in self.strategies] if self.strategies else None,
                   location=dict(self.location) if self.location is not None else None,
                   requester=self.requester)
        return out

    @classmethod
    def from_copy(cls, doc: Mapping) -> Task:
        strategies = doc.get("strategies")
        return cls(doc["task"], doc["source"], doc["state"], doc["why"], doc["priority"],
                   doc.get("request_id"), doc.get("submitted"), doc.get("started"),
                   doc.get("ended"), tuple(doc.get("coalition", ())), doc.get("deadline"),
                   weight=doc.get("weight"),
                   strategies=tuple(tuple(float(v) for v in r) for r in strategies)
                   if strategies else None,
                   location=dict(doc["location"]) if doc.get("location") is not None else None,
                   requester=doc.get("requester", ""))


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
    version: int = 0  # counts changes: the leader publishes the book when it moved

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

    def submit(self, req: TaskRequest, library_names, wall: float,
               requester: str = "") -> tuple[Task, bool]:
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
        if len(self.tasks) >= MAX_LIVE_TASKS:
            raise ValueError(f"at most {MAX_LIVE_TASKS} live tasks in the book")
        if req.strategies is None and req.name not in library_names:
            raise ValueError(one_line(f"task {req.name!r} is not in the strategy library: "
                                      "give its strategies"))
        task = Task(req.name, "request", priority=req.priority, request_id=req.request_id,
                    submitted=wall, deadline=req.deadline, why="submitted", weight=req.weight,
                    strategies=req.strategies, location=dict(req.location),
                    requester=requester)
        self.version += 1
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
        self.version += 1
        self.ended[name] = task
        while len(self.ended) > MAX_ENDED_KEPT:
            self.ended.popitem(last=False)
        return task

    def planned_first(self, names, strategies: Mapping[str, int]) -> list[str]:
        """Of the live tasks `names`, those the allocator plans now, in their given order:
        the highest priority first, then the oldest, at most MAX_TASKS tasks and
        MAX_STRATEGIES_TOTAL strategies (`strategies`: each task's count)."""
        rank = {p: i for i, p in enumerate(PRIORITIES)}

        def key(item: tuple[int, str]) -> tuple:
            task = self.tasks.get(item[1])
            if task is None:
                return (0, 0.0, item[0])
            return (-rank.get(task.priority, 0), task.submitted or 0.0, item[0])

        chosen, total = set(), 0
        for _, name in sorted(enumerate(names), key=key):
            if len(chosen) == MAX_TASKS:
                break
            if total + strategies.get(name, 1) <= MAX_STRATEGIES_TOTAL:
                chosen.add(name)
                total += strategies.get(name, 1)
        return [n for n in names if n in chosen]

    def planned(self, coalitions: Mapping[str, tuple[str, ...]], wall: float,
                waiting: frozenset[str] = frozenset()) -> list[Task]:
        """A plan went out: each live task is active (with its coalition) or queued (in
        `waiting`: not planned, the allocator's room was taken by others).  Returns the
        tasks whose state or coalition changed."""
        changed = []
        for name, task in list(self.tasks.items()):
            members = tuple(coalitions.get(name, ()))
            state = "active" if members else "queued"
            why = "a coalition holds it" if members else \
                (f"waiting: the allocator plans {MAX_TASKS} tasks at once, by priority then age"
                 if name in waiting else "no coalition in this plan")
            if (state, members) == (task.state, task.coalition) and \
                    (why == task.why or task.why == "submitted" and name not in waiting):
                continue  # nothing new to tell
            task = replace(task, state=state, coalition=members, why=why,
                           started=task.started if task.started is not None or not members
                           else wall)
            self.tasks[name] = task
            changed.append(task)
        self.version += bool(changed)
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
                self.version += 1
            elif task.source == "file" and (task.priority, task.weight) != (priority, weight):
                self.tasks[name] = replace(task, priority=priority, weight=weight)
                self.version += 1
        return out

    # ------------------------------------------------------------------ the document
    def document(self, epoch: int, seq: int, coordinator: str) -> dict:
        """`task_book/1` (schemas/task-book.schema.json): every live task, the newest ended
        ones, each with what it was asked with; `epoch` and `seq` order the copies."""
        ended = list(self.ended.values())[-MAX_ENDED_COPIED:]
        return {"schema": "task_book/1", "epoch": epoch, "seq": seq,
                "coordinator": coordinator,
                "tasks": [t.copy() for t in (*self.tasks.values(), *ended)]}

    @classmethod
    def from_document(cls, doc: Mapping) -> TaskBook:
        """The book a `task_book/1` holds (checked against its schema by the caller)."""
        book = cls()
        for entry in doc["tasks"][:MAX_LIVE_TASKS + MAX_ENDED_COPIED]:
            task = Task.from_copy(entry)
            if task.state in ENDED:
                book.ended[task.name] = task
            elif len(book.tasks) < MAX_LIVE_TASKS:
                book.tasks[task.name] = task
            if task.request_id is not None:
                book.requests[task.request_id] = task.name
        return book


def _spec(s) -> tuple[str, str, float | None]:
    """(name, priority, weight) of a TaskSpec, or of a bare name (normal, no weight)."""
    if isinstance(s, str):
        return s, "normal", None
    return s.name, s.priority, s.weight
