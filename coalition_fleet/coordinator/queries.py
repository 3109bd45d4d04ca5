"""What the coordinator's queryables answer (docs/protocol.md, "Queryables").

Pure builders: the event thread calls them with the state it owns and sends the answer, so
every answer comes from one consistent moment, and from the plan the assignments came from.
"""

from __future__ import annotations

from coalition_fleet.allocation.documents import library_document
from coalition_fleet.allocation.model import StrategyLibrary, TaskSpec
from coalition_fleet.coordinator.leadership import Election
from coalition_fleet.coordinator.membership import Membership
from coalition_fleet.coordinator.planning import PlanRecord
from coalition_fleet.protocol import Rejections


def task_set(tasks: list[TaskSpec], finished: dict[str, str]) -> dict:
    """The task set and each task's state (task_set/1)."""
    return {"schema": "task_set/1",
            "tasks": [{"name": t.name, "location": dict(t.location),
                       "state": finished.get(t.name, "active")} for t in tasks]}


def plan(record: PlanRecord) -> dict | None:
    """The current plan (plan/1), with its explanation once it has been made; None before
    the first plan (the query is then answered with an error: there is no plan/1 to give)."""
    return record.message


def strategies(library: StrategyLibrary) -> dict:
    return library_document(library)


def status(fleet: str, election: Election, members: Membership, record: PlanRecord,
           traits: tuple[str, ...], tasks: list[TaskSpec], finished: dict[str, str],
           bridge_states: dict, link_stats: dict, mission_errors: int,
           rejections: Rejections, plans_made: int, events: list[tuple[float, str]]) -> dict:
    """The coordinator's status: role, team, agents, vehicles, rejections, recent events."""
    team, team_traits = members.team_maps()
    return {"fleet": fleet, "plan": record.number,
            "role": "leader" if election.leading else "standby", "epoch": election.epoch,
            "coordinators": election.count, "ignored_candidates": election.ignored,
            "traits": list(traits), "tasks": [t.name for t in tasks],
            "team": team, "team_traits": team_traits,
            "agents": sorted(members.registry.agents), "alive": sorted(members.alive),
            "released": sorted(members.released), "finished": dict(finished),
            "vehicles": bridge_states, "mavlink_links": link_stats,
            "vehicle_lost": sorted(members.vehicle_lost),
            "mission_refused": {a: why for a, (why, _) in members.mission_refused.items()},
            "mission_errors": mission_errors,
            "acknowledged": dict(members.acks),
            "rejections": {"total": rejections.total, "by_reason": dict(rejections.counts),
                           "recent": list(rejections.recent)},
            "plans_made": plans_made,
            "events": [{"t": t, "event": e} for t, e in events[-50:]]}
