"""Key expressions of a fleet (docs/protocol.md is the reference): the one place they are spelt.

Every key starts with `coalition/<fleet>/`, so fleets sharing a Zenoh network stay apart.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "coalition"
NAME = re.compile(r"^[A-Za-z0-9_.:-]{1,64}$")  # fleet names and agent ids: one key segment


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
        """`coalition/<fleet>/agent/<id>/<leaf>`; leaf: alive, advertisement, assignment, ack,
        status, mission, refusal, pose."""
        return f"{self.base}/agent/{check_name(agent_id, 'agent id')}/{leaf}"

    def agents(self, leaf: str) -> str:
        return f"{self.base}/agent/*/{leaf}"

    def task(self, task: str) -> str:
        return f"{self.base}/task/{task}/coalition"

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

    def operator(self, leaf: str) -> str:
        """`coalition/<fleet>/operator/<leaf>`; leaf: demonstration."""
        return f"{self.base}/operator/{leaf}"

    def coordinator(self, leaf: str) -> str:
        """`coalition/<fleet>/coordinator/<leaf>`; leaf: alive, status, plan, tasks, strategies,
        solve."""
        return f"{self.base}/coordinator/{leaf}"

    def agent_id(self, key: str) -> str | None:
        """The agent id in `coalition/<fleet>/agent/<id>/...`, or None."""
        parts = str(key).split("/")
        if len(parts) >= 4 and parts[0] == ROOT and parts[1] == self.fleet and parts[2] == "agent":
            return parts[3]
        return None


AGENT_LEAVES = {"advertisement": "advertisement/1", "assignment": "assignment/1", "ack": "ack/1",
                "status": "task_status/1", "alive": "presence/1", "mission": "mission/1",
                "refusal": "refusal/1", "pose": "pose/1"}
FLEET_LEAVES = {"plan": "plan/1", "explanation": "explanation/1", "tasks": "task_set/1"}


def message_type(key: str) -> str | None:
    """The message type a key carries (docs/protocol.md), or None for keys outside the
    message layout (queryables, candidacy tokens).  The parser of the layout built above."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        return None
    leaf = parts[-1]
    if len(parts) == 5 and parts[2] == "agent":
        return AGENT_LEAVES.get(leaf)
    if len(parts) == 5 and parts[2] == "task" and leaf == "coalition":
        return "coalition/1"
    if len(parts) == 3:
        return FLEET_LEAVES.get(leaf)
    if len(parts) == 4 and parts[2] == "operator" and leaf == "demonstration":
        return "demonstration/1"
    return None
