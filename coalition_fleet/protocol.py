"""The bus protocol: key expressions and message codec (docs/protocol.md is the reference).

Every key starts with `coalition/<fleet>/`, so fleets sharing a Zenoh network never see each
other's traffic.  Payloads are msgpack maps carrying `"schema": "<type>/<version>"`, checked
against the JSON Schemas of `schemas/` before use.  Pure: no Zenoh here.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import msgpack
from coalition_agent.keys import ROOT, Keys, check_name, message_type  # the SDK owns keys

from coalition_fleet.allocation.documents import one_line, validate

MAX_PAYLOAD = 64 * 1024  # bytes; larger payloads are rejected unread
# ... except the coordinator's fleet-wide messages, which grow with the fleet: a plan names
# every robot, up to three times (10,000 robots, the most a coordinator admits, with ids of
# 64 characters, the longest allowed, make at most about 2.1 MB)
MAX_FLEET_PAYLOAD = 4 * 1024 * 1024
FLEET_WIDE = frozenset({"plan/1", "explanation/1", "task_set/1"})
MAX_CLASSES = 64  # classes of rejection reasons counted apart; the rest count as "other"
MESSAGES = {  # schema tag → schema document kind
    "advertisement/1": "advertisement",
    "assignment/1": "assignment",
    "ack/1": "ack",
    "task_status/1": "task-status",
    "coalition/1": "coalition",
    "plan/1": "plan",
    "explanation/1": "explanation",
    "presence/1": "presence",  # written by the recorder from liveliness, never sent
    "demonstration/1": "demonstration",
    "task_set/1": "task-set",
    "mission/1": "mission",
    "refusal/1": "refusal",
    "pose/1": "pose",
}
__all__ = ["ROOT", "Keys", "check_name", "message_type", "MAX_PAYLOAD", "MAX_FLEET_PAYLOAD",
           "MESSAGES", "encode", "decode", "payload_limit", "check_subject", "Rejections"]


def payload_limit(tag: str) -> int:
    """The largest payload of message type `tag` that peers accept (docs/limits.md)."""
    return MAX_FLEET_PAYLOAD if tag in FLEET_WIDE else MAX_PAYLOAD


SUBJECT_FIELD = {  # messages about one agent: the field naming it, which its key must match
    "advertisement/1": "id", "ack/1": "agent", "task_status/1": "agent",
    "assignment/1": "agent", "mission/1": "agent", "refusal/1": "agent",
    "pose/1": "agent",
}


def check_subject(keys: Keys, key: str, tag: str, msg: dict) -> None:
    """ValueError unless a message about one agent names the agent of the key it came on:
    identity comes from the key (access control ties keys to credentials), never from the
    payload."""
    field_ = SUBJECT_FIELD.get(tag)
    if field_ is None:
        return
    subject, owner = msg.get(field_), keys.agent_id(key)
    if owner is None:  # e.g. a shard that is not the id's (docs/protocol.md, "Keys")
        raise ValueError(one_line(f"{key} is no agent's key in fleet {keys.fleet!r}"))
    if subject != owner:
        raise ValueError(one_line(f"{tag} names {subject!r}, not its key's agent {owner!r}"))


def encode(message: dict) -> bytes:
    """msgpack bytes of a message, validated first (a bug here is ours, not the peer's),
    and never larger than its receivers accept."""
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


@dataclass
class Rejections:
    """Counted rejections of bad bus input, by reason class; the last few kept for status."""

    counts: dict[str, int] = field(default_factory=dict)
    recent: list[str] = field(default_factory=list)
    keep: int = 20

    def add(self, key: str, reason: str) -> None:
        # the class of a reason: its words up to the first quote, digit or colon (our own
        # wording, never a peer's names or numbers), and at most MAX_CLASSES classes, so
        # that nothing a peer sends can grow the table
        kind = re.split(r"['\"\d:]", reason, maxsplit=1)[0].strip()[:40] or "other"
        if kind not in self.counts and \
                len(self.counts) >= MAX_CLASSES - ("other" not in self.counts):
            kind = "other"  # the last slot
        self.counts[kind] = self.counts.get(kind, 0) + 1
        self.recent = (self.recent + [f"{key}: {reason[:300]}"])[-self.keep:]

    @property
    def total(self) -> int:
        return sum(self.counts.values())
