"""The live team: agents as they advertise themselves, grouped into species (Q, N).

Pure: it knows nothing of the bus.  The coordinator feeds it advertisements and losses and
asks it for the current team.
"""

from __future__ import annotations

import hashlib
import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from coalition_fleet.allocation.limits import MAX_SPECIES, MAX_VALUE
from coalition_fleet.allocation.model import Team
from coalition_fleet.fleets import MAX_ROBOTS

GROUPINGS = ("species", "traits")
MAX_TRAIT = MAX_VALUE  # larger values would swamp the solver's tolerances (schema maximum too)
MAX_AGENTS = MAX_ROBOTS  # 10,000 in one team: a plan then fits its 4 MiB message
MAX_VARIANTS = 16  # variant species (members whose traits changed) in the whole team
MAX_WAITING = 10_000  # advertisements kept for agents whose presence has not come (yet)
WAITING_S = 10.0  # ... and for at most this long: a live agent re-advertises every 2 s


@dataclass(frozen=True)
class Agent:
    """One robot as it advertised itself."""

    id: str
    species: str
    traits: dict[str, float]
    mavlink: dict | None = None  # {"system": int, "component": int, "endpoint": "udp:..."}


@dataclass
class Registry:
    """Agents by id, grouped into species.

    `grouping="species"`: by advertised species name.  A species' reference traits come
    from configuration (`configure`, e.g. the coordinator's `--species FLEET.toml`) or, where
    none is given, from its first member.  An agent joining with traits that disagree with
    the reference is refused; with a configuration, so is one naming a species it lacks, and
    a first member cannot set a false reference for the real ones.  A member whose traits
    change at run time (a drained battery, a failed sensor) is kept, as a variant species
    `<name>~<digest of its traits>` shared by members with the same change (with a
    configuration, only a change down: a trait above the configured species' is refused, as
    a first advertisement's would be, since a `ground` member once advertised `aerial=1` and
    was planned for an aerial task); at most
    MAX_VARIANTS of them, and MAX_SPECIES species in all, so drifting traits cannot grow the
    problem without bound (200 distinct variants once took a re-plan to 9 s, and 1,000 the
    coordinator to 23 GB).  A member refused for that leaves the team until its traits fit.
    `grouping="traits"`: by identical trait vectors, whatever the names (MAX_SPECIES).
    """

    traits: tuple[str, ...]
    grouping: str = "species"
    rel_tol: float = 1e-9
    agents: dict[str, Agent] = field(default_factory=dict)
    reference: dict[str, dict[str, float]] = field(default_factory=dict)
    configured: bool = False  # references are fixed by configuration, not by first members
    # each member's species and how many members each species has, kept as they join and
    # leave (a species' name depends only on its reference, fixed while it has members)
    _names: dict[str, str] = field(default_factory=dict, repr=False)
    _sizes: Counter = field(default_factory=Counter, repr=False)

    def __post_init__(self) -> None:
        if self.grouping not in GROUPINGS:
            raise ValueError(f"grouping must be one of {', '.join(GROUPINGS)}")

    def configure(self, species: dict[str, dict[str, float]]) -> None:
        """Fix every species and its reference traits (all of `traits` each)."""
        if len(species) > MAX_SPECIES:
            raise ValueError(f"{len(species)} species configured: at most {MAX_SPECIES}")
        for name, traits in species.items():
            missing = [t for t in self.traits if t not in traits]
            if missing:
                raise ValueError(f"configured species {name!r} lacks traits {missing}")
        self.reference = {n: {t: float(v[t]) for t in self.traits} for n, v in species.items()}
        self.configured = True

    def check(self, agent: Agent) -> None:
        """Raise ValueError (one line) if this advertisement cannot join the team."""
        missing = [t for t in self.traits if t not in agent.traits]
        if missing:
            raise ValueError(f"agent {agent.id!r} does not advertise traits {missing}")
        for t in self.traits:
            v = agent.traits[t]
            if not isinstance(v, int | float) or isinstance(v, bool) or \
                    (isinstance(v, float) and not math.isfinite(v)):  # huge ints: below
                raise ValueError(f"agent {agent.id!r}: trait {t!r} is not a finite number")
            if v < 0 or v > MAX_TRAIT:
                raise ValueError(f"agent {agent.id!r}: trait {t!r} is outside [0, {MAX_TRAIT:g}]")
        if agent.id not in self.agents and len(self.agents) >= MAX_AGENTS:
            raise ValueError(f"agent {agent.id!r} would be agent {len(self.agents) + 1}: at "
                             f"most {MAX_AGENTS} are allowed")
        ref = self.reference.get(agent.species)
        if self.grouping == "species" and self.configured and ref is None:
            raise ValueError(f"agent {agent.id!r} names species {agent.species!r}, which is "
                             "not configured")
        if self.grouping == "species" and agent.id not in self.agents and ref is not None \
                and not self._same_traits(ref, agent.traits):
            raise ValueError(f"agent {agent.id!r} joins species {agent.species!r} with traits "
                             "that disagree with the species' reference")
        if self.grouping == "species" and self.configured and ref is not None:
            above = [t for t in self.traits if agent.traits[t] > ref[t] and
                     not math.isclose(agent.traits[t], ref[t], rel_tol=self.rel_tol,
                                      abs_tol=1e-12)]
            if above:  # a member's later advertisement, held to its species too (issue 39)
                raise ValueError(f"agent {agent.id!r} advertises traits {above} above its "
                                 f"configured species {agent.species!r}")
        self._check_room(agent)

    def _check_room(self, agent: Agent) -> None:
        """The species this agent would make (a variant, or a trait vector) must fit."""
        name = self._species_name(agent)
        sizes = Counter(self._sizes)
        if agent.id in self._names:
            sizes[self._names[agent.id]] -= 1
        if sizes[name] > 0:
            return
        others = [n for n, k in sizes.items() if k > 0]
        if len(others) >= MAX_SPECIES:
            raise ValueError(f"agent {agent.id!r} would make species {len(others) + 1}: at "
                             f"most {MAX_SPECIES} are allowed")
        if self.grouping == "species" and "~" in name and \
                sum("~" in o for o in others) >= MAX_VARIANTS:
            raise ValueError(f"agent {agent.id!r}'s changed traits would make variant species "
                             f"{MAX_VARIANTS + 1}: at most {MAX_VARIANTS} are allowed")

    def _same_traits(self, a: dict[str, float], b: dict[str, float]) -> bool:
        return all(math.isclose(a[t], b[t], rel_tol=self.rel_tol, abs_tol=1e-12)
                   for t in self.traits)

    def _same(self, a: Agent, b: Agent) -> bool:
        return self._same_traits(a.traits, b.traits)

    def upsert(self, agent: Agent) -> bool:
        """Add or update an agent; True if the team changed (new agent or new traits)."""
        self.check(agent)
        old = self.agents.get(agent.id)
        self._forget(agent.id)
        self.agents[agent.id] = agent
        self.reference.setdefault(agent.species, dict(agent.traits))
        self._names[agent.id] = name = self._species_name(agent)
        self._sizes[name] += 1
        return old is None or old.species != agent.species or not self._same(old, agent)

    def _forget(self, agent_id: str) -> None:
        name = self._names.pop(agent_id, None)
        if name is not None:
            self._sizes[name] -= 1
            if not self._sizes[name]:
                del self._sizes[name]

    def remove(self, agent_id: str) -> bool:
        self._forget(agent_id)
        agent = self.agents.pop(agent_id, None)
        if agent is not None and not self.configured and \
                not any(a.species == agent.species for a in self.agents.values()):
            self.reference.pop(agent.species, None)  # the next member sets it afresh
        return agent is not None

    def species_of(self, agent: Agent) -> str:
        return self._species_name(agent)

    def _species_name(self, agent: Agent) -> str:
        """The species `agent` belongs to, as it advertises itself now."""
        vector = ",".join(f"{agent.traits[t]:.12g}" for t in self.traits)
        if self.grouping == "traits":
            return "traits:" + vector
        ref = self.reference.get(agent.species)
        if ref is None or self._same_traits(ref, agent.traits):
            return agent.species
        return f"{agent.species}~{hashlib.sha1(vector.encode()).hexdigest()[:6]}"

    def members(self) -> dict[str, list[str]]:
        """Species name → its agents' ids (sorted), species in order of first id."""
        out: dict[str, list[str]] = {}
        names = self._names  # each member's species, kept as it joined (its reference is
        for aid in sorted(self.agents):  # fixed while the species has members)
            name = names.get(aid)
            out.setdefault(name if name is not None else self.species_of(self.agents[aid]),
                           []).append(aid)
        return out

    def snapshot(self, ids) -> Registry:
        """A copy holding only `ids` (same species references, so variants stay variants)."""
        out = Registry(self.traits, self.grouping, self.rel_tol, configured=self.configured)
        out.agents = {a: self.agents[a] for a in ids if a in self.agents}
        out.reference = dict(self.reference)
        out._names = {a: self._names[a] for a in out.agents if a in self._names}
        out._sizes = Counter(out._names.values())
        return out

    def team(self) -> tuple[Team, dict[str, list[str]]]:
        """The species-trait matrix Q and counts N of the live team, and who is in each."""
        members = self.members()
        names = tuple(members)
        Q = np.array([[self.agents[ids[0]].traits[t] for t in self.traits]
                      for ids in members.values()], float).reshape(len(names), len(self.traits))
        N = np.array([len(ids) for ids in members.values()], np.int64)
        return Team(names, self.traits, Q, N), members


@dataclass
class Membership:
    """Who is in the fleet and who can be planned for.

    Plain state with no Zenoh and no lock: the coordinator's event thread owns it and feeds
    it what the bus says (presence, advertisements, acknowledgements, vehicle news); other
    threads read only what the coordinator publishes from it.
    """

    registry: Registry
    alive: set[str] = field(default_factory=set)  # presence tokens seen
    adverts: dict[str, Agent] = field(default_factory=dict)  # last valid advertisement
    released: set[str] = field(default_factory=set)  # gave their assignment back
    holds: dict[str, str | None] = field(default_factory=dict)  # the task each says it holds
    sessions: dict[str, str] = field(default_factory=dict)  # each agent's session nonce
    vehicle_lost: set[str] = field(default_factory=set)  # heartbeat stopped
    mission_refused: dict[str, tuple[str, float]] = field(default_factory=dict)  # why, retry at
    acks: dict[str, int] = field(default_factory=dict)  # plan number each acknowledged
    last_advert: dict[str, bytes] = field(default_factory=dict)  # last accepted payload
    # agents that advertised without presence, oldest first, with when: bounded, so that
    # advertisements nobody stands behind cannot pile up (1M of them once held 97 MiB)
    waiting: dict[str, float] = field(default_factory=dict)
    expired: int = 0  # advertisements dropped from `waiting`

    @classmethod
    def of(cls, traits: tuple[str, ...], grouping: str = "species",
           species: dict[str, dict[str, float]] | None = None) -> Membership:
        registry = Registry(traits, grouping)
        if species is not None:
            registry.configure(species)
        return cls(registry)

    def available(self, aid: str) -> bool:
        """Present, admitted, holding on to its work, and (if aerial) with a working link."""
        return aid in self.alive and aid in self.registry.agents and \
            aid not in self.released and aid not in self.vehicle_lost and \
            aid not in self.mission_refused

    def planned(self) -> Registry:
        """The team plans are made for: the available agents."""
        return self.registry.snapshot(a for a in self.registry.agents if self.available(a))

    def repeat(self, aid: str, payload: bytes) -> bool:
        """Whether `payload` is the periodic repeat of an advertisement already applied."""
        return self.last_advert.get(aid) == payload

    def advertised(self, agent: Agent, holds: str | None, now: float) -> None:
        """Keep an agent's latest valid advertisement (and the task it says it holds); one
        without presence waits for it, at most WAITING_S and MAX_WAITING of them."""
        self.adverts[agent.id] = agent
        self.holds[agent.id] = holds
        if agent.id in self.alive:
            return
        self.waiting.pop(agent.id, None)
        self.waiting[agent.id] = now
        while self.waiting:
            aid, since = next(iter(self.waiting.items()))
            if len(self.waiting) <= MAX_WAITING and now - since <= WAITING_S:
                break
            del self.waiting[aid]
            self.adverts.pop(aid, None)
            self.holds.pop(aid, None)
            self.expired += 1

    def appeared(self, aid: str) -> Agent | None:
        """A presence token appeared; returns its advertisement to admit, if one came first."""
        self.alive.add(aid)
        self.waiting.pop(aid, None)
        return self.adverts.get(aid)

    def vanished(self, aid: str) -> bool:
        """A presence token went away: forget the agent; True if the team changed."""
        self.alive.discard(aid)
        for table in (self.acks, self.sessions, self.adverts, self.holds, self.last_advert,
                      self.mission_refused, self.waiting):
            table.pop(aid, None)
        self.released.discard(aid)
        self.vehicle_lost.discard(aid)
        return self.registry.remove(aid)

    def restarted(self, aid: str, nonce: str | None) -> bool:
        """Record the agent's session nonce; True if it is a new process under a known id."""
        if nonce is None:
            return False
        again = self.sessions.get(aid, nonce) != nonce
        self.sessions[aid] = nonce
        if again:
            self.mission_refused.pop(aid, None)
        return again

    def admit(self, agent: Agent) -> bool:
        """Join or update the team; True if it changed.  ValueError (one line) if refused:
        a member refused (its changed traits no longer fit) leaves the team."""
        try:
            changed = self.registry.upsert(agent)
        except ValueError:
            self.registry.remove(agent.id)
            raise
        if changed:
            self.released.discard(agent.id)
            self.mission_refused.pop(agent.id, None)
        return changed

    def team_maps(self) -> tuple[dict[str, int], dict[str, list[float]]]:
        """The planned team as plan/1 gives it: species → count, and species → traits (in
        the order of the library's traits); one shape wherever a team is published."""
        reg = self.planned()
        if not reg.agents:
            return {}, {}
        team, _ = reg.team()
        return ({s: int(n) for s, n in zip(team.species, team.N)},
                {s: [float(v) for v in q] for s, q in zip(team.species, team.Q)})
