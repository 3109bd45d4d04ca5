"""A task's priority as the allocator sees it: a weight w_m, and whether it is a must task.

The priorities are ordered low < normal < high < must.  Their weights are powers of 4 so that
one step up counts as much as four tasks one step down (a task's term w_m‖ŷ_m − Qᵀx_m‖²):
0.25, 1 and 4, with `normal` the paper's 1.  A must task also weighs 4, and is met before any
other task gets a robot when the team can meet every must task together
(lexicographic.py; docs/solver.md, "Weights, must and shortfall-first").  An explicit
weight, where a document gives one, replaces the priority's.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

PRIORITIES = ("low", "normal", "high", "must")
PRIORITY_WEIGHTS = {"low": 0.25, "normal": 1.0, "high": 4.0, "must": 4.0}
DEFAULT_PRIORITY = "normal"


def rank(priority: str) -> int:
    """The priority's place in the order (low 0 … must 3)."""
    return PRIORITIES.index(priority)


def weights_and_must(priorities: Sequence[str],
                     weights: Sequence[float | None] | None = None
                     ) -> tuple[np.ndarray | None, np.ndarray | None]:
    """`allocate`'s `weights` and `must` for tasks of these priorities (and explicit weights,
    None where a task has none): None for each when it changes nothing (all weights 1, no must
    task), so that such a fleet is solved as the paper's program."""
    for p in priorities:
        if p not in PRIORITY_WEIGHTS:
            raise ValueError(f"priority must be one of {', '.join(PRIORITIES)}, got {p!r}")
    explicit = list(weights) if weights is not None else [None] * len(priorities)
    w = np.array([PRIORITY_WEIGHTS[p] if e is None else float(e)
                  for p, e in zip(priorities, explicit)], float)
    must = np.array([p == "must" for p in priorities], bool)
    return (None if (w == 1.0).all() else w), (must if must.any() else None)
