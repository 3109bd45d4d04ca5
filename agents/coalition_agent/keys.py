"""Key expressions of a fleet (docs/protocol.md is the reference): the one place they are spelt.

Every key starts with `coalition/<fleet>/`, so fleets sharing a Zenoh network stay apart.

A robot's keys carry a shard a level above its id, `agent/<shard>/<id>/<leaf>`, so that no
level of the key space holds one key per robot: Zenoh's routers walk every key of a level
for each declaration and for each sample on a key they hold no declaration for, and at
10,000 robots under one `agent/` that walk was what a mesh could not keep up with
(docs/reliability.md, "Ten thousand robots").  The shard is computed from the id alone, so
anyone can spell a robot's keys: CRC-32 (IEEE 802.3, as zlib's and Ethernet's) of the id's
UTF-8 bytes, modulo 64, as two lowercase hex digits.
"""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass

from .messages import LEAVES

ROOT = "coalition"
# The fleet every command defaults to (coordinator, record, operator, foxglove, a FLEET.toml
# without `fleet`, docs/sdk.md's robot): the one the shipped fleet files and the demo run,
# so a new user's robot, recorder and console meet the demo without a flag.  Until
# 2026-12-25 the commands said "demo" and the demo "robotarium": nothing met.
DEFAULT_FLEET = "robotarium"
NAME = re.compile(r"^[A-Za-z0-9_.:-]{1,64}$")  # fleet names and agent ids: one key segment
SHARDS = 64
# the `mavlink.endpoint` an agent advertises when its MAVLink link is carried over Zenoh, on
# its own `@mavlink/up` and `@mavlink/down` keys (Keys.mavlink, coalition_agent.tunnel)
TUNNEL = "zenoh"


def shard(agent_id: str) -> str:
    """The key segment above an agent's id: `crc32(id) mod 64` as two hex digits."""
    return f"{zlib.crc32(agent_id.encode()) % SHARDS:02x}"


def check_name(value: str, what: str) -> str:
    if not isinstance(value, str) or not NAME.fullmatch(value):  # "x\n" is no name
        shown = repr(value) if len(repr(value)) <= 80 else repr(value)[:79] + "…"
        raise ValueError(f"{what} {shown} must be 1-64 of A-Z a-z 0-9 _ . : -")
    return value


@dataclass(frozen=True)
class Keys:
    """Every key expression of one fleet."""

    fleet: str

    def __post_init__(self) -> None:
        check_name(self.fleet, "fleet name")

    @property
    def base(self) -> str:
        return f"{ROOT}/{self.fleet}"

    def agent(self, agent_id: str, leaf: str) -> str:
        """`coalition/<fleet>/agent/<shard>/<id>/<leaf>`; leaf: alive, advertisement,
        assignment, ack, status, mission, refusal, pose."""
        check_name(agent_id, "agent id")
        return f"{self.base}/agent/{shard(agent_id)}/{agent_id}/{leaf}"

    def mavlink(self, agent_id: str, direction: str) -> str:
        """`coalition/<fleet>/agent/<shard>/<id>/@mavlink/<up|down>`: the agent's MAVLink link
        carried over Zenoh (coalition_agent.tunnel), `up` from its autopilot, `down` to it.
        `@mavlink` is a verbatim chunk: no wildcard matches it, so the recorder's, console's
        and bridge's `coalition/<fleet>/**` never receive the link's datagrams, and only the
        coordinator that talks to the vehicle subscribes to them."""
        if direction not in ("up", "down"):
            raise ValueError(f"MAVLink direction {direction!r} is not up or down")
        return self.agent(agent_id, f"@mavlink/{direction}")

    def agents(self, leaf: str) -> str:
        """Every agent's `leaf`: `coalition/<fleet>/agent/*/*/<leaf>`."""
        return f"{self.base}/agent/*/*/{leaf}"

    def task(self, task: str) -> str:
        return f"{self.base}/task/{task}/coalition"

    def task_state(self, task: str) -> str:
        """`coalition/<fleet>/task/<task>/state`: the task's life (task_state/1)."""
        return f"{self.base}/task/{task}/state"

    @property
    def tasks_all(self) -> str:
        return f"{self.base}/task/*/coalition"

    @property
    def plan(self) -> str:
        return f"{self.base}/plan"

    @property
    def explanation(self) -> str:
        """Why the plan is what it is, published after the plan it explains."""
        return f"{self.base}/explanation"

    @property
    def task_set(self) -> str:
        return f"{self.base}/tasks"

    @property
    def book(self) -> str:
        """`coalition/<fleet>/book`: the leader's task book (task_book/1), and the key on which
        those who keep it answer queries for it."""
        return f"{self.base}/book"

    def operator(self, leaf: str) -> str:
        """`coalition/<fleet>/operator/<leaf>`; leaf: demonstration."""
        return f"{self.base}/operator/{leaf}"

    def coordinator(self, leaf: str) -> str:
        """`coalition/<fleet>/coordinator/<leaf>`; leaf: alive, status, plan, tasks, strategies,
        solve, tasks/submit, tasks/cancel (each of the last two also with `/<requester>`)."""
        return f"{self.base}/coordinator/{leaf}"

    def agent_id(self, key: str) -> str | None:
        """The agent id in `coalition/<fleet>/agent/<shard>/<id>/...`, or None (also when the
        shard is not the id's: no key names an agent twice)."""
        parts = str(key).split("/")
        if len(parts) >= 5 and parts[0] == ROOT and parts[1] == self.fleet \
                and parts[2] == "agent" and _sharded(parts[3], parts[4]):
            return parts[4]
        return None


def _sharded(segment: str, agent_id: str) -> bool:
    return NAME.fullmatch(agent_id) is not None and segment == shard(agent_id)


def relayout(key: str) -> str:
    """A key of the layout before shards (`coalition/<fleet>/agent/<id>/<leaf>`, logs
    recorded until 2026-12-19) in today's layout; any other key unchanged."""
    parts = str(key).split("/")
    if len(parts) == 5 and parts[0] == ROOT and parts[2] == "agent" and NAME.fullmatch(parts[3]):
        return "/".join([*parts[:3], shard(parts[3]), *parts[3:]])
    return str(key)


AGENT_LEAVES = dict(LEAVES["agent"])  # leaf → tag, derived from messages.REGISTRY
FLEET_LEAVES = dict(LEAVES["fleet"])
_SCOPED = {"task": 5, "operator": 4}  # scope → parts of its keys (`task/<task>/<leaf>`, ...)


def message_type(key: str) -> str | None:
    """The message type a key carries (docs/protocol.md), or None for keys outside the
    message layout (queryables, candidacy tokens, a shard that is not the id's).  The parser
    of the layout built above, by the leaves of `messages.REGISTRY`."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        return None
    leaf = parts[-1]
    if len(parts) == 6 and parts[2] == "agent" and _sharded(parts[3], parts[4]):
        return AGENT_LEAVES.get(leaf)
    if len(parts) == 3:
        return FLEET_LEAVES.get(leaf)
    if _SCOPED.get(parts[2]) == len(parts):
        return LEAVES[parts[2]].get(leaf)
    return None
