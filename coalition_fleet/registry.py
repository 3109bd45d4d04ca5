"""The live team: agents as they advertise themselves, grouped into species (Q, N).

Pure: it knows nothing of the bus.  The coordinator feeds it advertisements and losses and
asks it for the current team.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .model import Team

GROUPINGS = ("species", "traits")


@dataclass(frozen=True)
class Agent:
    """One robot as it advertised itself."""

    id: str
    species: str
    traits: dict[str, float]
    mavlink: dict | None = None  # {"system": int, "component": int, "endpoint": "udp:..."}


@dataclass
class Registry:
    """Agents by id; species from the advertised names (`grouping="species"`: a member whose
    traits disagree with its species' first member is rejected) or from identical trait
    vectors (`grouping="traits"`)."""

    traits: tuple[str, ...]
    grouping: str = "species"
    rel_tol: float = 1e-9
    agents: dict[str, Agent] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.grouping not in GROUPINGS:
            raise ValueError(f"grouping must be one of {', '.join(GROUPINGS)}")

    def check(self, agent: Agent) -> None:
        """Raise ValueError (one line) if this advertisement cannot join the team."""
        missing = [t for t in self.traits if t not in agent.traits]
        if missing:
            raise ValueError(f"agent {agent.id!r} does not advertise traits {missing}")
        for t in self.traits:
            v = agent.traits[t]
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"agent {agent.id!r}: trait {t!r} is not a finite number")
            if v < 0:
                raise ValueError(f"agent {agent.id!r}: trait {t!r} is negative")
        if self.grouping == "species":
            for other in self.agents.values():
                if other.species == agent.species and other.id != agent.id:
                    if not self._same(other, agent):
                        raise ValueError(
                            f"agent {agent.id!r} advertises species {agent.species!r} with "
                            f"traits that disagree with {other.id!r}'s")
                    break

    def _same(self, a: Agent, b: Agent) -> bool:
        return all(math.isclose(a.traits[t], b.traits[t], rel_tol=self.rel_tol, abs_tol=1e-12)
                   for t in self.traits)

    def upsert(self, agent: Agent) -> bool:
        """Add or update an agent; True if the team changed (new agent or new traits)."""
        self.check(agent)
        old = self.agents.get(agent.id)
        self.agents[agent.id] = agent
        return old is None or old.species != agent.species or not self._same(old, agent)

    def remove(self, agent_id: str) -> bool:
        return self.agents.pop(agent_id, None) is not None

    def species_of(self, agent: Agent) -> str:
        if self.grouping == "species":
            return agent.species
        return "traits:" + ",".join(f"{agent.traits[t]:g}" for t in self.traits)

    def members(self) -> dict[str, list[str]]:
        """Species name → its agents' ids (sorted), species in order of first id."""
        out: dict[str, list[str]] = {}
        for aid in sorted(self.agents):
            out.setdefault(self.species_of(self.agents[aid]), []).append(aid)
        return out

    def team(self) -> tuple[Team, dict[str, list[str]]]:
        """The species-trait matrix Q and counts N of the live team, and who is in each."""
        members = self.members()
        names = tuple(members)
        Q = np.array([[self.agents[ids[0]].traits[t] for t in self.traits]
                      for ids in members.values()], float).reshape(len(names), len(self.traits))
        N = np.array([len(ids) for ids in members.values()], np.int64)
        return Team(names, self.traits, Q, N), members
