"""What the coordinator's core asks of its shell: typed commands, each one act on the bus,
a vehicle or a thread.  The shell runs them in the order given (daemon.py, `Outbox`).

No Zenoh here: keys are the shell's; a command says what, to whom.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

from coalition_fleet.coordinator.planning import Context, PlanRecord


@dataclass(frozen=True)
class Publish:
    """A plan: plan/1 first, then each assignment/1 in `assignments` (agent → message),
    then every coalition/1, then task_set/1 if it changed (None: unchanged).  `record` is
    what queries answer from now on."""

    record: PlanRecord
    assignments: tuple[tuple[str, Mapping], ...]
    coalitions: tuple[Mapping, ...]
    task_set: Mapping | None


@dataclass(frozen=True)
class PublishExplanation:
    """A plan's explanation is ready: `record` (the plan with it) replaces the current one,
    and explanation/1 goes out."""

    record: PlanRecord
    message: Mapping


@dataclass(frozen=True)
class Explain:
    """Explain plan `plan` on the explainer's thread (`make` computes it: pure, slow)."""

    plan: int
    make: Callable[[], dict]


@dataclass(frozen=True)
class Solve:
    """Start an anytime search for `context` (`SearchUpdate` events tell its news)."""

    ticket: int
    context: Context
    time_limit_s: float


@dataclass(frozen=True)
class Cancel:
    """Stop search `ticket` at its next node."""

    ticket: int


@dataclass(frozen=True)
class Refuse:
    """refusal/1 to an agent on its own key (dropped, not queued, under congestion)."""

    agent: str
    message: Mapping


@dataclass(frozen=True)
class Announce:
    """mission/1: a vehicle's news on its agent's key."""

    agent: str
    message: Mapping


@dataclass(frozen=True)
class Attach:
    """Start talking to an agent's vehicle over MAVLink."""

    agent: str
    system: int
    component: int
    endpoint: str


@dataclass(frozen=True)
class Detach:
    """Stop talking to an agent's vehicle (clearing its mission first, if it answers)."""

    agent: str
    clear_first: bool = True


@dataclass(frozen=True)
class Mission:
    """The mission an aerial unit should fly under plan `plan` (task None: none)."""

    agent: str
    plan: int
    task: str | None
    site: Mapping | None


@dataclass(frozen=True)
class Verify:
    """Ask who answers on candidate `name`'s key (`CandidateVerified` tells)."""

    name: str


@dataclass(frozen=True)
class Lead:
    """This coordinator now leads: answer the fleet's queries."""


@dataclass(frozen=True)
class StandBy:
    """Another coordinator leads: stop answering queries and let go of the vehicles."""

    agents: tuple[str, ...]


@dataclass(frozen=True)
class TaskState:
    """task_state/1 on the task's own key: a task's life changed."""

    message: Mapping


@dataclass(frozen=True)
class PublishBook:
    """task_book/1 on `book`: the task book changed (or a new leader holds it), sent before
    the answer to the request that changed it, so that a standby holds every task a
    requester was told of."""

    message: Mapping


@dataclass(frozen=True)
class Answer:
    """Reply to a query the core was handed (`handle`, the shell's): a JSON document, or a
    one-line refusal (`error`)."""

    handle: object
    document: Mapping | None = None
    error: str | None = None


Command = (Publish | PublishExplanation | Explain | Solve | Cancel | Refuse | Announce | Attach
           | Detach | Mission | Verify | Lead | StandBy | TaskState | PublishBook | Answer)
