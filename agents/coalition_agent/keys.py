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
        status, mission."""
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
