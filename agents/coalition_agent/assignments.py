"""Which messages on a robot's assignment key it may obey (docs/sdk.md, "What it ignores")."""

from __future__ import annotations

import time

MAX_EPOCH_AHEAD_NS = 24 * 3600 * 10**9  # an epoch is a coordinator's clock: at most a day ahead


def assignment_problem(msg, agent_id: str, now_ns: int | None = None) -> str | None:
    """Why `msg` is not an assignment this agent may obey (None: it may).

    It must be an assignment/1 for this agent (schemas/assignment.schema.json): plan and
    epoch whole numbers in range, task a name or null, strategy a number or null, coalition a
    list of ids, relaxed a boolean.  An epoch is its coordinator's start time in ns, so an
    epoch more than a day ahead of this robot's clock is not trusted: obeyed, it would
    outrank every real coordinator's assignments for good.
    """
    if not isinstance(msg, dict) or msg.get("schema") != "assignment/1":
        return "not an assignment/1"
    if msg.get("agent") != agent_id:
        return "for another agent"
    plan, epoch = msg.get("plan"), msg.get("epoch", 0)
    if not (type(plan) is int and 0 <= plan < 2**53):
        return "plan is not a whole number in range"
    if not (type(epoch) is int and 0 <= epoch < 2**63):
        return "epoch is not a whole number in range"
    if epoch > (time.time_ns() if now_ns is None else now_ns) + MAX_EPOCH_AHEAD_NS:
        return "epoch more than a day ahead of this clock"
    task, strategy, coalition = msg.get("task"), msg.get("strategy"), msg.get("coalition", [])
    if task is not None and not (isinstance(task, str) and 0 < len(task) <= 128):
        return "task is not a name"
    if strategy is not None and type(strategy) is not int:
        return "strategy is not a number"
    if not (isinstance(coalition, list) and len(coalition) <= 100_000
            and all(isinstance(a, str) for a in coalition)):
        return "coalition is not a list of ids"
    if type(msg.get("relaxed", False)) is not bool:
        return "relaxed is not a boolean"
    return None
