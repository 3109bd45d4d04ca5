"""Peers of an older bus protocol, or on a wrong shard: told, counted, logged once each.

A robot written from last week's docs/protocol.md (keys `agent/<id>/…`, protocol 1) used to
re-advertise into silence: nothing subscribed to its keys, nothing was counted, and nobody,
the robot least, knew why it stayed off the team.  A key change may be needed; silence about
it is the defect.  So the coordinator listens on the older layout's advertisement key too,
and a robot that advertises there, or on today's layout with a shard that is not its id's,
or with an older `protocol` (`coalition_agent.version`), is answered with a `refusal/1` on
the refusal key *of the layout it spoke* (the key it listens to), which says which version
the fleet speaks and where the documentation is.  Each such robot is counted by version,
logged once, and listed in the status's `protocol.outdated`, which the console shows.

What is said is rationed as refusals are (`Refusals`: one a second per key, the same again
after 5 s), and what is remembered is bounded (MAX_TRACKED robots), so made-up ids cannot
grow the coordinator.  Pure: no Zenoh; the daemon's event thread asks it and puts what it
returns.  Only the leader answers (a standby says nothing on the bus).
"""

from __future__ import annotations

import logging
from collections import Counter, OrderedDict
from dataclasses import dataclass, field

from coalition_agent.keys import NAME, ROOT, shard
from coalition_agent.version import (
    DOCS,
    OLDEST,
    PROTOCOL,
    UNDERSTOOD,
    advertised_version,
    notice,
)

from coalition_fleet.coordinator.membership import MAX_TRAIT
from coalition_fleet.coordinator.refusals import MAX_TRACKED, Refusals, refusal_message

log = logging.getLogger("coalition_fleet.coordinator")
SHOWN = 100  # outdated robots listed in the status (all are counted)


def older_advertisement_key(fleet: str) -> str:
    """Where a robot of protocol 1 advertises: `coalition/<fleet>/agent/*/advertisement`."""
    return f"{ROOT}/{fleet}/agent/*/advertisement"


@dataclass(frozen=True)
class Spoken:
    """What an advertisement's key (and payload) say of its sender's protocol."""

    agent: str
    version: int  # 0: today's layout, but on a wrong shard
    reply: str  # the refusal key of the layout it spoke
    key_shard: str | None = None  # the wrong shard, if that is what is wrong


def spoken(fleet: str, key: str) -> Spoken | None:
    """An advertisement key of an older layout or a wrong shard, or None (today's, or no
    advertisement key of this fleet)."""
    parts = str(key).split("/")
    if len(parts) < 5 or parts[0] != ROOT or parts[1] != fleet or parts[2] != "agent" \
            or parts[-1] != "advertisement":
        return None
    reply = "/".join([*parts[:-1], "refusal"])
    if len(parts) == 5 and NAME.fullmatch(parts[3]):
        return Spoken(parts[3], 1, reply)
    if len(parts) == 6 and NAME.fullmatch(parts[4]) and parts[3] != shard(parts[4]):
        return Spoken(parts[4], 0, reply, key_shard=parts[3][:8])
    return None


@dataclass
class Versions:
    """Robots heard speaking an older protocol or on a wrong shard (module docstring)."""

    traits: tuple[str, ...]
    refusals: Refusals = field(default_factory=Refusals)
    outdated: OrderedDict[str, int] = field(default_factory=OrderedDict)  # id → version
    wrong_shard: OrderedDict[str, str] = field(default_factory=OrderedDict)  # id → its shard
    heard: Counter = field(default_factory=Counter)  # advertisements by version ("0": shard)
    told: int = 0  # notices sent
    _said: dict[str, str] = field(default_factory=dict)  # robot → session told (understood)
    _logged: OrderedDict[str, None] = field(default_factory=OrderedDict)  # logged once each

    def older_key(self, fleet: str, key: str, leading: bool, epoch: int,
                  now: float) -> tuple[str, dict] | None:
        """An advertisement on an older layout or a wrong shard (already rejected and
        counted by the inbound pipeline): remember it, and the notice due, as (key,
        refusal/1), if any."""
        s = spoken(fleet, key)
        if s is None:
            return None
        self.heard[str(s.version)] += 1
        if s.version == 0:
            self._remember(self.wrong_shard, s.agent, s.key_shard, "on shard "
                           f"{s.key_shard}, not its id's {shard(s.agent)}")
            reason = notice(PROTOCOL, s.key_shard, shard(s.agent))
        else:
            self._remember(self.outdated, s.agent, s.version, f"speaks bus protocol "
                           f"{s.version} (keys agent/<id>/…), not {PROTOCOL}")
            reason = notice(s.version)
        return self._tell(s.reply, s.agent, reason, leading, epoch, now)

    def advertised(self, agent: str, msg, reply: str, leading: bool, epoch: int,
                   now: float) -> tuple[str, dict] | None:
        """An accepted advertisement on today's layout: one of an older version that is
        still understood is told once per robot process (its session nonce)."""
        version = advertised_version(msg)
        self.heard[str(version)] += 1
        if version >= PROTOCOL:
            if agent in self.outdated:
                del self.outdated[agent]  # upgraded
            return None
        self._remember(self.outdated, agent, version, f"speaks bus protocol {version}, "
                       f"not {PROTOCOL}" + (" (still understood)" if version in UNDERSTOOD
                                            else ""))
        session = str(msg.get("session"))
        if self._said.get(agent) == session:
            return None
        told = self._tell(reply, agent, notice(version), leading, epoch, now)
        if told is not None:
            self._said[agent] = session
            while len(self._said) > MAX_TRACKED:
                self._said.pop(next(iter(self._said)))
        return told

    def gone(self, agent: str) -> None:
        """A robot's presence ended: it is no longer outdated in the fleet (its count
        stays)."""
        self.outdated.pop(agent, None)
        self._said.pop(agent, None)

    def _remember(self, table: OrderedDict, agent: str, value, why: str) -> None:
        if agent not in self._logged:
            log.warning("robot %s %s: told which version this fleet speaks (%s)", agent,
                        why, DOCS)
            self._logged[agent] = None
            while len(self._logged) > MAX_TRACKED:
                self._logged.popitem(last=False)
        table[agent] = value
        table.move_to_end(agent)
        while len(table) > MAX_TRACKED:
            table.popitem(last=False)

    def _tell(self, reply: str, agent: str, reason: str, leading: bool, epoch: int,
              now: float) -> tuple[str, dict] | None:
        if not leading or not self.refusals.due(reply, reason, now):
            return None
        self.told += 1
        msg = refusal_message(agent, epoch, reason, self.traits, MAX_TRAIT, None)
        msg.update(protocol=PROTOCOL, docs=DOCS)
        return reply, msg

    def status(self) -> dict:
        """The status reply's `protocol` (schemas/status.schema.json)."""
        return {"version": PROTOCOL, "understood": sorted(UNDERSTOOD), "oldest": OLDEST,
                "docs": DOCS,
                "outdated": dict(list(self.outdated.items())[-SHOWN:]),
                "outdated_total": len(self.outdated),
                "wrong_shard": dict(list(self.wrong_shard.items())[-SHOWN:]),
                "heard": dict(self.heard), "told": self.told}
