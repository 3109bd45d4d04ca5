"""The largest problem the allocator takes, and the most demonstrations learning takes,
checked before any work (docs/limits.md).

Why these numbers: the node QPs are dense in tasks × species, the strict hull LP grows with
the strategies times the species, and the heuristics' batches with species² × strategies.
At the largest sizes below one solve stays under 0.5 GiB and within its time limit plus a
few percent (docs/limits.md, "Measured"); beyond them memory grew with the square of the
species until the coordinator was killed (issue 15: 800 species, 3 GiB, one query).
The JSON Schemas in `schemas/` carry the same numbers (tests/test_limits.py compares them).
"""

from __future__ import annotations

import numpy as np

MAX_TASKS = 32
MAX_SPECIES = 64
MAX_TRAITS = 32
MAX_STRATEGIES = 256  # per task
MAX_STRATEGIES_TOTAL = 1024  # over all tasks: the hull LP has one block per strategy
MAX_COUNT = 10_000  # robots of one species
MAX_VALUE = 1e9  # a trait or a requirement; larger values swamp the solver's tolerances
# a task's weight (docs/solver.md, "Weights, must and shortfall-first"): a ratio of 10⁶
# between two tasks keeps every term well above the solver's relative tolerances
MIN_WEIGHT, MAX_WEIGHT = 1e-3, 1e3
MAX_DEMONSTRATIONS = 5000  # per learning run: clustering holds n² / 2 distances per task


def check_problem(Q: np.ndarray, N: np.ndarray, Y: list[np.ndarray]) -> None:
    """ValueError (one line, naming the limit) unless (Q, N, Y) is a problem within limits.

    Sizes are checked before values, so an oversized problem costs no more than its shape.
    """
    Q, N = np.asarray(Q), np.asarray(N)
    if Q.ndim != 2 or N.ndim != 1 or len(N) != Q.shape[0]:
        raise ValueError(f"expected Q of species × traits and N of species, got Q "
                         f"{Q.shape} and N {N.shape}")
    S, U = Q.shape
    _at_most("tasks", len(Y), MAX_TASKS)
    _at_most("species", S, MAX_SPECIES)
    _at_most("traits", U, MAX_TRAITS)
    if S == 0 or U == 0:
        raise ValueError("a problem needs at least one species and one trait")
    total = 0
    for m, Ym in enumerate(Y):
        shape = np.shape(Ym)
        rows = 1 if len(shape) == 1 else shape[0]
        if len(shape) not in (1, 2) or shape[-1] != U or rows == 0:
            raise ValueError(f"task {m}: expected strategies of {U} traits, got shape {shape}")
        _at_most(f"strategies of task {m}", rows, MAX_STRATEGIES)
        total += rows
    _at_most("strategies in all", total, MAX_STRATEGIES_TOTAL)
    if not np.issubdtype(N.dtype, np.integer) and not np.array_equal(N, np.round(N)):
        raise ValueError("robot counts must be whole numbers")
    if N.size and (N.min() < 0 or N.max() > MAX_COUNT):
        raise ValueError(f"robot counts must be within [0, {MAX_COUNT}] "
                         f"(limit MAX_COUNT), got {N.min()}..{N.max()}")
    _values("traits", Q)
    for m, Ym in enumerate(Y):
        _values(f"requirements of task {m}", np.asarray(Ym, float))


def _at_most(what: str, n: int, limit: int) -> None:
    if n > limit:
        raise ValueError(f"{n} {what}: at most {limit} are allowed (docs/limits.md)")


def _values(what: str, a: np.ndarray) -> None:
    a = np.asarray(a, float)
    if not np.isfinite(a).all() or (a < 0).any() or (a > MAX_VALUE).any():
        raise ValueError(f"{what} must be finite numbers within [0, {MAX_VALUE:g}] "
                         "(docs/limits.md)")


def check_weights(weights, M: int) -> np.ndarray | None:
    """The task weights as an array, or None when absent or all 1 (the paper's program,
    computed on its own unweighted path); ValueError (one line) unless there is one weight
    per task, each within [MIN_WEIGHT, MAX_WEIGHT]."""
    if weights is None:
        return None
    w = np.asarray(weights, float)
    if w.shape != (M,):
        raise ValueError(f"expected one weight per task ({M}), got shape {w.shape}")
    if not np.isfinite(w).all() or (w < MIN_WEIGHT).any() or (w > MAX_WEIGHT).any():
        raise ValueError(f"task weights must be within [{MIN_WEIGHT:g}, {MAX_WEIGHT:g}] "
                         "(docs/limits.md)")
    return None if (w == 1.0).all() else w


def check_must(must, M: int) -> np.ndarray | None:
    """The must flags as a bool array, or None when absent or none is set."""
    if must is None:
        return None
    a = np.asarray(must)
    if a.shape != (M,) or a.dtype != bool:
        raise ValueError(f"expected one must flag (true/false) per task ({M}), got "
                         f"{a.dtype} of shape {a.shape}")
    return a if a.any() else None
