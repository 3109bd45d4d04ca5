"""The bus protocol: key expressions and message codec (docs/protocol.md is the reference).

Every key starts with `coalition/<fleet>/`, so fleets sharing a Zenoh network never see each
other's traffic.  Payloads are msgpack maps carrying `"schema": "<type>/<version>"`, checked
against the JSON Schemas of `schemas/` before use.  Pure: no Zenoh here.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import msgpack
from coalition_agent.keys import (  # the SDK owns keys
    AGENT_LEAVES,
    ROOT,
    Keys,
    check_name,
    message_type,
)
from coalition_agent.messages import (
    MAX_FLEET_PAYLOAD,
    MAX_LISTED,
    MAX_PAYLOAD,
    REGISTRY,
    MessageType,
    Record,
)

from coalition_fleet.allocation.documents import one_line, validate

MESSAGES = {t.tag: t.schema for t in REGISTRY.values()}  # tag → schema document kind
FLEET_WIDE = frozenset(t.tag for t in REGISTRY.values() if t.fleet_wide)
TEAM_SIZED = frozenset(t.tag for t in REGISTRY.values() if t.team_sized)
SUBJECT_FIELD = {  # messages about one agent: the field naming it, which its key must match
    t.tag: t.subject for t in REGISTRY.values() if t.subject is not None}
MAX_CLASSES = 64  # classes of rejection reasons counted apart; the rest count as "other"
__all__ = ["ROOT", "Keys", "check_name", "message_type", "MAX_PAYLOAD", "MAX_FLEET_PAYLOAD",
           "MAX_LISTED", "TEAM_SIZED",
           "MESSAGES", "REGISTRY", "encode", "decode", "payload_limit", "check_subject",
           "Rejections", "Inbound", "Rejected", "Record"]


def payload_limit(tag: str) -> int:
    """The largest payload of message type `tag` that peers accept (docs/limits.md)."""
    entry = REGISTRY.get(tag)
    return entry.limit if entry is not None else MAX_PAYLOAD


def check_subject(keys: Keys, key: str, tag: str, msg: dict) -> None:
    """ValueError unless a message about one agent names the agent of the key it came on:
    identity comes from the key (access control ties keys to credentials), never from the
    payload."""
    field_ = SUBJECT_FIELD.get(tag)
    if field_ is None:
        return
    subject, owner = msg.get(field_), keys.agent_id(key)
    if owner is None:  # e.g. a shard that is not the id's (docs/protocol.md, "Keys")
        raise ValueError(one_line(f"no agent's key in fleet {keys.fleet!r}: {key!r}"))
    if subject != owner:
        raise ValueError(one_line(f"another agent than the key names: {tag} names {subject!r}, "
                                  f"not its key's agent {owner!r}"))


def encode(message: dict | Record) -> bytes:
    """msgpack bytes of a message (or a record's), validated first (a bug here is ours, not
    the peer's), and never larger than its receivers accept."""
    if isinstance(message, Record):
        message = message.to_message()
    decode_checked(message)
    payload = msgpack.packb(message, use_bin_type=True)
    if len(payload) > payload_limit(message["schema"]):
        raise ValueError(f"{message['schema']} of {len(payload)} bytes exceeds "
                         f"{payload_limit(message['schema'])}")
    return payload


def decode(payload: bytes, expect: str) -> dict:
    """Decode and validate a payload of message type `expect` (a key of MESSAGES).

    Raises ValueError with a one-line reason for anything malformed, oversized, of another
    type or against its schema.
    """
    if len(payload) > payload_limit(expect):
        raise ValueError(f"payload of {len(payload)} bytes exceeds {payload_limit(expect)}")
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise ValueError(f"not msgpack: {type(exc).__name__}") from None
    if not isinstance(msg, dict):
        raise ValueError("payload is not a map")
    _check_json_like(msg)
    if msg.get("schema") != expect:
        raise ValueError(one_line(f"expected schema {expect!r}, got {msg.get('schema')!r}"))
    return decode_checked(msg)


MAX_DEPTH = 32  # nesting of maps and arrays in a message


def _check_json_like(msg: dict) -> None:
    """What JSON could carry, and only that: maps with string keys, arrays, strings, numbers,
    booleans and null, nested at most MAX_DEPTH deep (the schemas speak of nothing else, and
    the validator cannot even sort the errors of a map keyed by both text and bytes)."""
    stack = [(msg, 1)]
    while stack:
        value, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise ValueError(f"message nested deeper than {MAX_DEPTH}")
        if isinstance(value, dict):
            if not all(isinstance(k, str) for k in value):
                raise ValueError("message map with a key that is not a string")
            stack.extend((v, depth + 1) for v in value.values())
        elif isinstance(value, list | tuple):
            stack.extend((v, depth + 1) for v in value)
        elif not (value is None or isinstance(value, str | int | float | bool)):
            raise ValueError(f"message holds {type(value).__name__}, which JSON has no word for")


def decode_checked(msg: dict) -> dict:
    tag = msg.get("schema")
    if not isinstance(tag, str) or tag not in MESSAGES:  # a list is not even hashable
        raise ValueError(one_line(f"unknown message schema {tag!r}"))
    try:
        validate(msg, MESSAGES[tag])
    except RecursionError:
        raise ValueError("message nested too deeply") from None
    return msg


CLASS_END = re.compile(r"['\"\d:/]")  # where a reason's class ends (Rejections)


def reason_class(reason: str) -> str:
    """The class a rejection reason is counted under: its first words, up to the first
    quote, digit, colon or slash, at most 40 characters ("other" if none)."""
    return CLASS_END.split(reason, maxsplit=1)[0].strip()[:40] or "other"


@dataclass
class Rejections:
    """Counted rejections of bad bus input, by reason class; the last few kept for status."""

    counts: dict[str, int] = field(default_factory=dict)
    recent: list[str] = field(default_factory=list)
    keep: int = 20

    def add(self, key: str, reason: str) -> None:
        # the class of a reason: its words up to the first quote, digit, colon or slash
        # (our own wording, never a peer's names, numbers or keys: a reason that began with
        # a key once made "coalition/robotarium/agent/" a class), and at most MAX_CLASSES
        # classes, so that nothing a peer sends can grow the table
        kind = reason_class(reason)
        if kind not in self.counts and \
                len(self.counts) >= MAX_CLASSES - ("other" not in self.counts):
            kind = "other"  # the last slot
        self.counts[kind] = self.counts.get(kind, 0) + 1
        self.recent = (self.recent + [f"{key}: {reason[:300]}"])[-self.keep:]

    @property
    def total(self) -> int:
        return sum(self.counts.values())


@dataclass(frozen=True)
class Rejected:
    """A message `Inbound.accept` refused, and counted already: why, in one line of our own
    wording (its class, the words before the first quote, digit or colon, is what
    `Rejections` counts), with what the key said about it."""

    key: str
    reason: str
    tag: str | None = None  # the key's message type, if it has one
    agent: str | None = None  # the agent the key names, if it names one


class Inbound:
    """The one way a message comes in off the bus: `accept(key, payload)` gives the typed
    record (`coalition_agent.messages`), or a `Rejected` counted in `rejections`.

    The checks, in order, each before any work the next one costs:

    1. the key: this fleet's, of a message type (`keys.message_type`; a put on a liveliness
       key is none), and for an agent's key the agent it names (`keys.agent_id`: a shard that
       is not the id's names no agent);
    2. the payload's size against the type's limit (`MessageType.limit`), unread;
    3. msgpack, JSON-like content and the type's JSON Schema (`decode`);
    4. identity: a message about one agent must name the key's agent (`MessageType.subject`),
       since access control ties keys, not payloads, to credentials.

    Pure and not thread-safe by itself: call it from one thread (a daemon's event thread),
    or give the `lock` that guards `rejections` where other threads read them.  Deletes
    (zenoh's DELETE samples) carry no message: callers skip them before.
    """

    def __init__(self, keys: Keys, rejections: Rejections | None = None, *,
                 lock=None) -> None:
        self.keys = keys
        self.rejections = rejections if rejections is not None else Rejections()
        self._lock = lock

    def route(self, key: str) -> tuple[MessageType, str | None] | Rejected:
        """Step 1 alone: the message type `key` carries and the agent it names (None for a
        fleet's key), or its rejection (counted).  For a caller that acts on the key before
        the payload (a repeat of the last accepted payload skips decoding); `accept` does
        it first."""
        key = str(key)
        tag = message_type(key)
        parts = key.split("/")
        if tag is None or parts[1] != self.keys.fleet:
            return self._reject(key, self._no_type(parts, key))
        entry = REGISTRY[tag]
        agent = self.keys.agent_id(key) if entry.per_agent else None
        if entry.sender == "liveliness":
            return self._reject(key, f"a put on a liveliness key: {key!r}", tag, agent)
        return entry, agent

    def accept(self, key: str, payload: bytes) -> Record | Rejected:
        """The record of `payload` put on `key`, or its rejection (counted)."""
        key = str(key)
        routed = self.route(key)
        if isinstance(routed, Rejected):
            return routed
        entry, agent = routed
        tag = entry.tag
        if len(payload) > entry.limit:
            return self._reject(key, f"payload of {len(payload)} bytes exceeds {entry.limit}",
                                tag, agent)
        try:
            msg = decode(payload, tag)
            if entry.subject is not None and msg.get(entry.subject) != agent:
                raise ValueError(one_line(f"another agent than the key names: {tag} names "
                                          f"{msg.get(entry.subject)!r}, not its key's agent "
                                          f"{agent!r}"))
            return entry.record.from_message(msg)
        except ValueError as exc:  # msgpack's ExtraData is one too
            return self._reject(key, one_line(str(exc)), tag, agent)

    def _no_type(self, parts: list[str], key: str) -> str:
        if len(parts) == 6 and parts[0] == ROOT and parts[1] == self.keys.fleet \
                and parts[2] == "agent" and parts[5] in AGENT_LEAVES:
            return one_line(f"wrong shard: {key!r} is no agent's key in fleet "
                            f"{self.keys.fleet!r}")
        if len(parts) == 5 and parts[0] == ROOT and parts[1] == self.keys.fleet \
                and parts[2] == "agent" and parts[4] in AGENT_LEAVES:
            return one_line(f"older key layout: {key!r} is agent/<id>/<leaf>, protocol 1 "
                            "(docs/protocol.md, Versions)")
        return one_line(f"no message type on key {key!r}")

    def _reject(self, key: str, reason: str, tag: str | None = None,
                agent: str | None = None) -> Rejected:
        if self._lock is None:
            self.rejections.add(key, reason)
        else:
            with self._lock:
                self.rejections.add(key, reason)
        return Rejected(key, reason, tag, agent)

