"""What the coordinator's core hears: typed events, each one thing the bus, a vehicle, a
search or a timer said.

The shell (daemon.py) makes them: its Zenoh callbacks and threads decode and enqueue, and
its event thread hands each to `CoordinatorCore.handle`.  Identity is the key's: `agent` is
the agent the key names, never a payload's field.  No Zenoh here, no threads, no clock.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from coalition_fleet.allocation.model import TaskSpec
from coalition_fleet.allocation.solver import Allocation, Incumbent
from coalition_fleet.mavlink.bridge import MissionEvent


@dataclass(frozen=True)
class Started:
    """The shell is up: the core elects (and, leading, starts to plan)."""


@dataclass(frozen=True)
class Tick:
    """A timer the core asked for (`CoordinatorCore.due`) has come: planning budget, the
    debounce, the settle bound, a refused vehicle's retry."""


@dataclass(frozen=True)
class Presence:
    """An agent's liveliness token appeared (present) or went."""

    agent: str
    present: bool


@dataclass(frozen=True)
class Advertised:
    """An agent's advertisement/1, decoded and checked (schema, identity); `payload` is
    the bytes it came in, so that its periodic repeats can be skipped unread."""

    agent: str
    message: Mapping
    payload: bytes


@dataclass(frozen=True)
class Acked:
    """An agent's ack/1, decoded and checked."""

    agent: str
    message: Mapping


@dataclass(frozen=True)
class Reported:
    """An agent's task_status/1, decoded and checked."""

    agent: str
    message: Mapping


@dataclass(frozen=True)
class Rejected:
    """Bad input from the bus (or a query the shell could not take): counted; a refused
    advertisement is also answered with refusal/1 on the agent's own key."""

    key: str
    reason: str
    agent: str | None = None  # the agent the key names, if any
    advertisement: bool = False  # on an advertisement key: the robot is told
    counted: bool = False  # already counted (by the shell's `protocol.Inbound`)


@dataclass(frozen=True)
class CandidateSeen:
    """A coordinator's candidate token appeared or went (docs/protocol.md, "Leadership")."""

    name: str
    present: bool


@dataclass(frozen=True)
class CandidateVerified:
    """The answer to the verification query on a candidate's key: the session id that
    replied, or None."""

    name: str
    replier: str | None


@dataclass(frozen=True)
class VehicleNews:
    """What an aerial unit's autopilot did (the MAVLink bridge), with its ids if known."""

    event: MissionEvent
    vehicle: Mapping  # {"system": int, "component": int}, or empty


@dataclass(frozen=True)
class VehicleUnreachable:
    """The bridge could not attach an agent's vehicle (a host that does not resolve, …)."""

    agent: str
    reason: str


@dataclass(frozen=True)
class SearchUpdate:
    """A search the core started (`Solve`) found an incumbent or ended: what it holds now."""

    ticket: int
    best: Incumbent | None
    result: Allocation | None
    error: BaseException | None = None


@dataclass(frozen=True)
class TasksChanged:
    """The task set was replaced (TASKS.toml edited); every task has library strategies."""

    tasks: tuple[TaskSpec, ...]


@dataclass(frozen=True)
class Explained:
    """The explainer finished plan `plan`'s explanation."""

    plan: int
    explanation: Mapping


@dataclass(frozen=True)
class Noted:
    """A line for the coordinator's timeline (the demo's own actions, say)."""

    text: str


@dataclass(frozen=True)
class TaskSubmitted:
    """A `coordinator/tasks/submit[/<requester>]` query: its JSON document (the shell decoded
    it, bounded), the shell's handle to answer it by, and the requester its key names ("" if
    none: identity comes from the key, never from the payload)."""

    document: object
    handle: object
    requester: str = ""


@dataclass(frozen=True)
class TaskCancelRequested:
    """A `coordinator/tasks/cancel` query: {"name": ...}, and the handle to answer by."""

    document: object
    handle: object


@dataclass(frozen=True)
class BookHeard:
    """A `task_book/1` from another coordinator (published, or the answer to this one's
    query when it started), checked against its schema by the shell."""

    document: Mapping


Event = (Started | Tick | Presence | Advertised | Acked | Reported | Rejected | CandidateSeen
         | CandidateVerified | VehicleNews | VehicleUnreachable | SearchUpdate | TasksChanged
         | Explained | Noted | TaskSubmitted | TaskCancelRequested | BookHeard)
