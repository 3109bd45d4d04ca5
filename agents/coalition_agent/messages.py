"""The message types of the bus, in one table, and the typed records they decode to.

`REGISTRY` has one `MessageType` per tag (docs/protocol.md, "Message types"): its key's leaf
and where that key lives, its schema's name, the payload field naming the agent it is about,
its payload limit, and who sends it.  Everything else derives from it, so a new message type
is one row here: the key parser (`keys.message_type`, `AGENT_LEAVES`, `FLEET_LEAVES`), the
schema table and limits of `coalition_fleet.protocol`, what the recorder writes and what
replay sends by default.  It lives in the SDK because the SDK owns the key layout, and a
robot's computer has only eclipse-zenoh and msgpack.

Records (`Advertisement`, `Assignment`, …) are frozen dataclasses, one per type, built from a
decoded message: what the SDK hands to a robot's callbacks, and what
`coalition_fleet.protocol.Inbound` returns.  The SDK checks only the field types
(`Record.from_message`); `coalition_fleet.protocol` checks the full JSON Schema of `schemas/`
first.  For one release a record also is the (read-only) dict it came from (`msg["task"]`,
`msg.get("epoch")`, `json.dumps(msg)`, equal to that dict), as callbacks received dicts
until 2026-12-25 (docs/sdk.md, "Records").  Attributes are read-only: arrays become tuples
and maps read-only views (one level deep); the dict access returns the message as decoded.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, ClassVar

MAX_PAYLOAD = 64 * 1024  # bytes; larger payloads are rejected unread
# ... except the coordinator's fleet-wide messages, which grow with the fleet: a plan names
# every robot, up to three times (10,000 robots, the most a coordinator admits, with ids of
# 64 characters, the longest allowed, make at most about 2.1 MB)
MAX_FLEET_PAYLOAD = 4 * 1024 * 1024
# and a coalition's (coalition/1, task_state/1), which names every member of one task: up
# to the whole team.  An assignment/1 stays within MAX_PAYLOAD: it lists at most MAX_LISTED
# of its coalition's members (with ids of 64 characters, 17 KB), and says how many there
# are in all (`coalition_size`); 1,200 members once made it 79 KB, and none was told
MAX_LISTED = 256

_NUMBER = (int, float)
_NULL = type(None)


def _f(*types: type, optional: bool = False, default: Any = None):
    """A record field and the Python types its value may have on the wire (none given:
    any); an optional field is absent from the message when it is None."""
    meta = {"types": types, "optional": optional}
    return field(default=default, metadata=meta) if optional else field(metadata=meta)


def _freeze(value: Any) -> Any:
    if isinstance(value, list | tuple):
        return tuple(value)
    if isinstance(value, Mapping):
        return MappingProxyType(dict(value))
    return value


def _thaw(value: Any) -> Any:
    if isinstance(value, tuple):
        return list(value)
    if isinstance(value, MappingProxyType):
        return dict(value)
    return value


def _is(value: Any, types: tuple[type, ...]) -> bool:
    if not types:
        return True
    if type(value) is bool:  # a boolean is no number on the wire
        return bool in types
    return isinstance(value, types)


def _read_only(self, *args, **kwargs):
    raise TypeError(f"a {type(self).__name__} record is read-only: use to_message() for a "
                    f"dict to change")


@dataclass(frozen=True, eq=False, kw_only=True)
class Record(dict):
    """A message of one type, checked; `TAG` is its tag (set from REGISTRY).

    Also, for one release, a read-only dict holding the message as it came (the deprecated
    dict access, module docstring): so a record equals the dict it was made of, and
    whatever took a message dict until now (json, msgpack, a JSON Schema validator, `a["task"]`)
    still takes it.  The attributes are the record's own API.
    """

    TAG: ClassVar[str] = ""

    def __post_init__(self) -> None:  # made by hand: the message is the fields
        wire = {"schema": self.TAG}
        for name, _, optional in self._spec():
            value = getattr(self, name)
            if value is not None or not optional:
                wire[name] = _thaw(value)
            object.__setattr__(self, name, _freeze(value))  # as a decoded record's
        why = type(self).problem(wire)
        if why is not None:
            raise ValueError(f"{self.TAG}: {why}")
        dict.update(self, wire)

    @classmethod
    def _spec(cls) -> tuple[tuple[str, tuple[type, ...], bool], ...]:
        """(name, types, optional) of each field, worked out once per class: a recorder or a
        coordinator makes tens of thousands of records a second."""
        spec = cls.__dict__.get("_SPEC")
        if spec is None:
            spec = tuple((f.name, f.metadata["types"], f.metadata["optional"])
                         for f in dataclasses.fields(cls))
            cls._SPEC = spec
        return spec

    @classmethod
    def problem(cls, msg: Any) -> str | None:
        """Why `msg` is no message of this type by its fields' types (None: it is one).
        Light: the JSON Schema's ranges, patterns and nested shapes are
        `coalition_fleet.protocol`'s to check."""
        if not isinstance(msg, Mapping) or msg.get("schema") != cls.TAG:
            return f"not a {cls.TAG}"
        for name, types, optional in cls._spec():
            if name not in msg:
                if not optional:
                    return f"{name} is missing"
            elif not _is(msg[name], types):
                return f"{name} is a {type(msg[name]).__name__}"
        return None

    @classmethod
    def from_message(cls, msg: Mapping) -> Record:
        """The record of a decoded message; ValueError (one line) if its fields' types are
        wrong for this type."""
        why = cls.problem(msg)
        if why is not None:
            raise ValueError(f"{cls.TAG or cls.__name__}: {why}")
        record = dict.__new__(cls)  # as __init__ would, without its checks made above
        fields = record.__dict__
        for name, _, _ in cls._spec():
            fields[name] = _freeze(msg[name]) if name in msg else None  # optional: None
        dict.update(record, msg)
        return record

    def to_message(self) -> dict:
        """The message as a plain dict (a copy), to encode, keep or change."""
        return dict(self)

    def __reduce__(self):  # copy and pickle make it again from its message
        return type(self).from_message, (dict(self),)

    __setitem__ = __delitem__ = __ior__ = _read_only
    clear = pop = popitem = setdefault = update = _read_only


@dataclass(frozen=True, eq=False, kw_only=True)
class Advertisement(Record):
    """A robot says who it is and what it brings (`advertisement/1`)."""

    id: str = _f(str)
    species: str = _f(str)
    traits: Mapping[str, float] = _f(dict)
    mavlink: Mapping | None = _f(dict, optional=True)
    session: str | None = _f(str, optional=True)
    holds: Mapping | None = _f(dict, optional=True)
    protocol: int | None = _f(int, optional=True)  # absent: version 2 (coalition_agent.version)


@dataclass(frozen=True, eq=False, kw_only=True)
class Assignment(Record):
    """The coordinator gives a robot its task, or none (`task` None: idle)."""

    plan: int = _f(int)
    agent: str = _f(str)
    task: str | None = _f(str, _NULL)
    strategy: int | None = _f(int, _NULL, optional=True)
    coalition: tuple[str, ...] | None = _f(list, optional=True)  # at most MAX_LISTED ...
    coalition_size: int | None = _f(int, optional=True)  # ... of this many (coalition/1: all)
    relaxed: bool | None = _f(bool, optional=True)
    epoch: int | None = _f(int, optional=True)
    site: Mapping | None = _f(dict, optional=True)


@dataclass(frozen=True, eq=False, kw_only=True)
class Ack(Record):
    """A robot accepts or gives back an assignment (`ack/1`)."""

    plan: int = _f(int)
    agent: str = _f(str)
    state: str = _f(str)
    epoch: int | None = _f(int, optional=True)
    task: str | None = _f(str, _NULL, optional=True)


@dataclass(frozen=True, eq=False, kw_only=True)
class TaskStatus(Record):
    """A robot reports on its task (`task_status/1`)."""

    agent: str = _f(str)
    task: str = _f(str)
    state: str = _f(str)
    detail: str | None = _f(str, optional=True)
    progress: float | None = _f(*_NUMBER, optional=True)


@dataclass(frozen=True, eq=False, kw_only=True)
class Refusal(Record):
    """Why the coordinator refused a robot's advertisement (`refusal/1`)."""

    agent: str = _f(str)
    epoch: int = _f(int)
    reason: str = _f(str)
    traits: tuple[str, ...] = _f(list)
    max_trait: float = _f(*_NUMBER)
    accepted_species: tuple[str, ...] | None = _f(list, optional=True)
    protocol: int | None = _f(int, optional=True)  # a notice: the version the fleet speaks
    docs: str | None = _f(str, optional=True)  # ... and where it is documented


@dataclass(frozen=True, eq=False, kw_only=True)
class Pose(Record):
    """Where a robot is (`pose/1`)."""

    agent: str = _f(str)
    lat: float = _f(*_NUMBER)
    lon: float = _f(*_NUMBER)
    alt: float = _f(*_NUMBER)
    heading_deg: float | None = _f(*_NUMBER, optional=True)
    speed_m_s: float | None = _f(*_NUMBER, optional=True)


@dataclass(frozen=True, eq=False, kw_only=True)
class Mission(Record):
    """A MAVLink event of an aerial unit, as the coordinator's bridge saw it (`mission/1`)."""

    agent: str = _f(str)
    state: str = _f(str)
    plan: int | None = _f(int, _NULL, optional=True)
    task: str | None = _f(str, _NULL, optional=True)
    seq: int | None = _f(int, _NULL, optional=True)
    result: str | None = _f(str, _NULL, optional=True)
    system: int | None = _f(int, optional=True)
    component: int | None = _f(int, optional=True)
    detail: str | None = _f(str, optional=True)


@dataclass(frozen=True, eq=False, kw_only=True)
class Presence(Record):
    """A robot's liveliness token appeared or went (written by the recorder, never sent)."""

    agent: str = _f(str)
    alive: bool = _f(bool)


@dataclass(frozen=True, eq=False, kw_only=True)
class Coalition(Record):
    """The robots of one task in a plan, and what they bring against what it needs."""

    plan: int = _f(int)
    task: str = _f(str)
    members: tuple[str, ...] = _f(list)
    relaxed: bool = _f(bool)
    strategy: int | None = _f(int, _NULL, optional=True)
    counts: Mapping | None = _f(dict, optional=True)
    required: Mapping | None = _f(dict, optional=True)
    provided: Mapping | None = _f(dict, optional=True)
    shortfall: Mapping[str, float] | None = _f(dict, optional=True)  # 0 where a trait is met
    met: bool | None = _f(bool, optional=True)


@dataclass(frozen=True, eq=False, kw_only=True)
class Plan(Record):
    """The coordinator's plan for the whole fleet (`plan/1`)."""

    plan: int = _f(int)
    status: str = _f(str)
    relaxed: bool = _f(bool)
    assignments: Mapping[str, str] = _f(dict)
    objective: float | None = _f(*_NUMBER, _NULL, optional=True)
    idle: tuple[str, ...] | None = _f(list, optional=True)
    coalitions: tuple[Mapping, ...] | None = _f(list, optional=True)
    explanation: Mapping | None = _f(dict, optional=True)
    reason: str | None = _f(str, optional=True)
    solve_time_s: float | None = _f(*_NUMBER, optional=True)
    team: Mapping[str, int] | None = _f(dict, optional=True)
    team_traits: Mapping | None = _f(dict, optional=True)
    traits: tuple[str, ...] | None = _f(list, optional=True)
    optimal: bool | None = _f(bool, optional=True)
    improving: bool | None = _f(bool, optional=True)
    bound: float | None = _f(*_NUMBER, _NULL, optional=True)
    gap: float | None = _f(*_NUMBER, _NULL, optional=True)


@dataclass(frozen=True, eq=False, kw_only=True)
class Explanation(Record):
    """Why plan `plan` is what it is (`explanation/1`, after the plan)."""

    plan: int = _f(int)
    explanation: Mapping = _f(dict)


@dataclass(frozen=True, eq=False, kw_only=True)
class TaskSet(Record):
    """Every task, where it is and its state (`task_set/1`)."""

    tasks: tuple[Mapping, ...] = _f(list)


@dataclass(frozen=True, eq=False, kw_only=True)
class TaskState(Record):
    """A task's life changed (`task_state/1`, on `task/<name>/state`): queued, active with
    its coalition, completed, failed or cancelled, and why, with timestamps."""

    task: str = _f(str)
    state: str = _f(str)
    why: str = _f(str)
    source: str = _f(str)
    priority: str = _f(str)
    weight: float | None = _f(*_NUMBER, optional=True)  # an explicit weight, if given
    request_id: str | None = _f(str, _NULL)
    submitted: float | None = _f(*_NUMBER, _NULL)
    started: float | None = _f(*_NUMBER, _NULL)
    ended: float | None = _f(*_NUMBER, _NULL)
    coalition: tuple[str, ...] = _f(list)
    deadline: float | None = _f(*_NUMBER, _NULL)


@dataclass(frozen=True, eq=False, kw_only=True)
class TaskBook(Record):
    """The leader's task book (`task_book/1`, on `book`): every live task and the newest
    ended ones, each with what it was asked with, so that a standby, a restarted
    coordinator and the recorder hold it (docs/protocol.md, "Durable tasks")."""

    epoch: int = _f(int)
    seq: int = _f(int)
    coordinator: str = _f(str)
    tasks: tuple[Mapping, ...] = _f(list)


@dataclass(frozen=True, eq=False, kw_only=True)
class Demonstration(Record):
    """An operator's demonstrated assignment for the live team (`demonstration/1`)."""

    traits: Any = _f()
    tasks: Any = _f()
    species: Any = _f()
    assignment: Any = _f()
    operator: str | None = _f(str, optional=True)
    source: str | None = _f(str, optional=True)


SCOPES = ("agent", "fleet", "task", "operator")  # where a key lives (MessageType.scope)
SENDERS = ("agent", "coordinator", "operator", "liveliness")


@dataclass(frozen=True)
class MessageType:
    """One message type: everything about it that does not depend on its schema file.

    `scope` says where its key lives under `coalition/<fleet>/`: "agent"
    (`agent/<shard>/<id>/<leaf>`), "fleet" (`<leaf>`), "task" (`task/<task>/<leaf>`),
    "operator" (`operator/<leaf>`).  `subject` is the payload field naming the agent the
    message is about, which must be the key's agent (identity comes from the key).
    `replayed`: what `coalition-fleet replay` sends by default, what the fleet said that a
    coordinator plans from (poses are the fleet's too, but many, and no plan needs them).
    """

    tag: str
    schema: str  # schemas/<schema>.schema.json, and the MCAP schema name
    scope: str
    leaf: str
    sender: str
    record: type[Record]
    subject: str | None = None
    replayed: bool = False
    team_sized: bool = False  # names a whole coalition's robots: the fleet-wide limit

    def __post_init__(self) -> None:
        if self.scope not in SCOPES or self.sender not in SENDERS:
            raise ValueError(f"{self.tag}: scope {self.scope!r}, sender {self.sender!r}")

    @property
    def fleet_wide(self) -> bool:
        """One message for the whole fleet, which grows with it (hence the larger limit)."""
        return self.scope == "fleet"

    @property
    def limit(self) -> int:
        """The largest payload receivers accept, in bytes (docs/limits.md)."""
        return MAX_FLEET_PAYLOAD if self.fleet_wide or self.team_sized else MAX_PAYLOAD

    @property
    def per_agent(self) -> bool:
        return self.scope == "agent"


REGISTRY: Mapping[str, MessageType] = MappingProxyType({t.tag: t for t in (
    MessageType("advertisement/1", "advertisement", "agent", "advertisement", "agent",
                Advertisement, subject="id", replayed=True),
    MessageType("assignment/1", "assignment", "agent", "assignment", "coordinator",
                Assignment, subject="agent"),
    MessageType("ack/1", "ack", "agent", "ack", "agent", Ack, subject="agent", replayed=True),
    MessageType("task_status/1", "task-status", "agent", "status", "agent", TaskStatus,
                subject="agent", replayed=True),
    MessageType("refusal/1", "refusal", "agent", "refusal", "coordinator", Refusal,
                subject="agent"),
    MessageType("pose/1", "pose", "agent", "pose", "agent", Pose, subject="agent"),
    MessageType("mission/1", "mission", "agent", "mission", "coordinator", Mission,
                subject="agent"),
    MessageType("presence/1", "presence", "agent", "alive", "liveliness", Presence,
                replayed=True),
    MessageType("coalition/1", "coalition", "task", "coalition", "coordinator", Coalition,
                team_sized=True),
    MessageType("plan/1", "plan", "fleet", "plan", "coordinator", Plan),
    MessageType("explanation/1", "explanation", "fleet", "explanation", "coordinator",
                Explanation),
    MessageType("task_set/1", "task-set", "fleet", "tasks", "coordinator", TaskSet),
    MessageType("task_state/1", "task-state", "task", "state", "coordinator", TaskState,
                team_sized=True),
    MessageType("task_book/1", "task-book", "fleet", "book", "coordinator", TaskBook),
    MessageType("demonstration/1", "demonstration", "operator", "demonstration", "operator",
                Demonstration, replayed=True),
)})
for _t in REGISTRY.values():
    _t.record.TAG = _t.tag  # the table is the one place a tag is spelt
LEAVES: Mapping[str, Mapping[str, str]] = MappingProxyType({  # scope → leaf → tag
    scope: MappingProxyType({t.leaf: t.tag for t in REGISTRY.values() if t.scope == scope})
    for scope in SCOPES})


def record(msg: Mapping) -> Record:
    """The record of a decoded message of any type (by its `schema` field); ValueError (one
    line) for an unknown type or fields of the wrong types."""
    tag = msg.get("schema") if isinstance(msg, Mapping) else None
    entry = REGISTRY.get(tag) if isinstance(tag, str) else None
    if entry is None:
        raise ValueError("unknown message schema")
    return entry.record.from_message(msg)
