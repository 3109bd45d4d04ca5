"""From species counts to robots: which agent joins which coalition.

An allocation says "task m gets X[m, s] robots of species s"; robots of one species are
interchangeable, so any choice is equally optimal, and we choose the one that moves the
fewest robots: an agent already on a task stays there while that task still wants robots of
its species.
"""

from __future__ import annotations

import numpy as np


def assign_agents(X: np.ndarray, tasks: list[str], species: list[str],
                  members: dict[str, list[str]], current: dict[str, str]) -> dict[str, str]:
    """Agent id → task for the allocation X (tasks × species); unassigned agents are absent.

    `current` is the previous agent → task map; agents keep their task where X allows.
    """
    out: dict[str, str] = {}
    for s, name in enumerate(species):
        ids = list(members.get(name, []))
        want = {t: int(X[m, s]) for m, t in enumerate(tasks)}
        if sum(want.values()) > len(ids):
            raise ValueError(f"allocation asks for {sum(want.values())} {name!r} robots, "
                             f"the team has {len(ids)}")
        free = []
        for aid in ids:  # stay where you are if your task still wants your species
            t = current.get(aid)
            if t is not None and want.get(t, 0) > 0:
                out[aid] = t
                want[t] -= 1
            else:
                free.append(aid)
        for t in tasks:  # the rest in a stable order
            while want[t] > 0:
                out[free.pop(0)] = t
                want[t] -= 1
    return out


def moved(before: dict[str, str], after: dict[str, str]) -> list[str]:
    """Agents whose assignment changed (including released and newly assigned ones)."""
    return sorted(a for a in set(before) | set(after) if before.get(a) != after.get(a))
