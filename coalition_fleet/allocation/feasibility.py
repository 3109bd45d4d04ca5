"""Whether a team can meet one strategy of every task at once: a feasibility MILP (HiGHS).

The strict program's pre-checks (the strategies' sums, the hull LP) are necessary conditions
only: a team whose hull LP has a point may still have no integer allocation that meets
every requirement.  The branch-and-bound then learns that only by exhausting its strict
tree, which in auto mode costs half of the budget before the relaxed program starts: NA's
under-resourced teams (240 strategies a task) spent 10,000 of their 20,000 nodes, 25–30 s,
there.  The integer question alone is a small MILP,

    find x_m ∈ Z^S, 0 ≤ x_m ≤ N, z_m one-hot
    s.t. Σ_m x_m ≤ N,   Qᵀx_m ≥ Ŷ_mᵀz_m (within the tolerance) for all m,

which HiGHS settles in milliseconds on such teams.  Only its "infeasible" is used as a
verdict: the rows are loosened by `SLACK` beyond the program's own tolerance, so an
allocation meeting the requirements by the program's rule is a point of the MILP, and a
MILP without points proves the strict program has none.  A point it finds is offered to
the search as an incumbent, which scores it by the program's rule (HiGHS's own tolerance
is looser); a search stopped at the node limit proves nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SLACK = 1e-6  # on the scaled requirements (at most 1): above HiGHS's feasibility tolerance


@dataclass
class Feasibility:
    """The MILP's answer: `infeasible` is a proof; `X` (M×S) a point within HiGHS's tolerance."""

    infeasible: bool
    X: np.ndarray | None


def strict_feasibility(Q: np.ndarray, N: np.ndarray, candidates: list[np.ndarray],
                       ftol: float, node_limit: int,
                       time_limit_s: float | None = None) -> Feasibility:
    """Search for an allocation meeting one of each task's `candidates` (scaled data).

    Bounded by `node_limit` HiGHS nodes (deterministic) and, where the caller has a clock,
    `time_limit_s`.  Pass the Pareto-minimal candidates: a strategy that asks at least as
    much as another of its task in every trait never makes a team feasible.
    """
    res = _milp(Q, N, candidates, ftol, False, node_limit, time_limit_s)
    if res.status == 2:  # HiGHS: infeasible
        return Feasibility(True, None)
    return Feasibility(False, _counts(res, Q.shape[0], len(candidates)))


def least_shortfall(Q: np.ndarray, N: np.ndarray, candidates: list[np.ndarray], ftol: float,
                    node_limit: int, time_limit_s: float | None = None) -> np.ndarray | None:
    """The same rows, each with a shortfall s ≥ 0 it may use, and Σ s minimised: the counts
    (M×S) of the best point HiGHS holds at its limit, None if it holds none.

    Where the feasibility MILP runs out of nodes without a point (large teams: 12 tasks ×
    16 species, 50–500 robots each, held none after 1,000 nodes and needed 20,000, about
    19 s, to find one), this form has a point from the start and its LP leads HiGHS towards
    s = 0: a strict allocation in 0.1–2.4 s on those teams.  A point at s = 0 is optimal, so
    HiGHS stops there.  Its answer is a start, never a verdict: a point with a shortfall left
    goes to the search, which repairs it or scores it as not meeting the requirements.
    """
    res = _milp(Q, N, candidates, ftol, True, node_limit, time_limit_s)
    return _counts(res, Q.shape[0], len(candidates))


def _counts(res, S: int, M: int) -> np.ndarray | None:
    if res.x is None:
        return None
    return np.rint(res.x[:M * S]).reshape(M, S).astype(np.int64)


def _milp(Q: np.ndarray, N: np.ndarray, candidates: list[np.ndarray], ftol: float,
          elastic: bool, node_limit: int, time_limit_s: float | None):
    """The module docstring's MILP (with `elastic`, a shortfall column on each requirement
    row and their sum as the objective), solved by HiGHS within the limits."""
    from scipy.optimize import Bounds, LinearConstraint, milp
    from scipy.sparse import coo_matrix

    S, U = Q.shape
    M = len(candidates)
    P = np.array([len(c) for c in candidates])
    nx, nz = M * S, int(P.sum())
    ns = M * U if elastic else 0  # shortfalls, one per requirement row
    zoff = np.r_[0, np.cumsum(P)]
    blocks, lo, hi = [], [], []
    row = 0
    for m, Ym in enumerate(candidates):
        # Qᵀx_m − Ŷ_mᵀz_m (+ s_m) ≥ −(ftol + SLACK), one row per trait
        r = np.repeat(row + np.arange(U), S)
        blocks.append((r, m * S + np.tile(np.arange(S), U), Q.T.ravel()))
        r = np.repeat(row + np.arange(U), P[m])
        blocks.append((r, nx + zoff[m] + np.tile(np.arange(P[m]), U), -Ym.T.ravel()))
        if elastic:
            blocks.append((row + np.arange(U), nx + nz + m * U + np.arange(U), np.ones(U)))
        lo += [-(ftol + SLACK)] * U
        hi += [np.inf] * U
        row += U
        blocks.append((np.full(P[m], row), nx + zoff[m] + np.arange(P[m]), np.ones(P[m])))
        lo.append(1.0)
        hi.append(1.0)
        row += 1
    for s in range(S):  # Σ_m x_m ≤ N
        blocks.append((np.full(M, row), np.arange(M) * S + s, np.ones(M)))
        lo.append(-np.inf)
        hi.append(float(N[s]))
        row += 1
    rows, cols, vals = (np.concatenate(part) for part in zip(*blocks))
    n = nx + nz + ns
    A = coo_matrix((vals, (rows, cols)), shape=(row, n)).tocsr()
    options: dict = {"node_limit": int(node_limit)}
    if time_limit_s is not None and np.isfinite(time_limit_s):
        options["time_limit"] = max(float(time_limit_s), 0.05)
    cost = np.r_[np.zeros(nx + nz), np.ones(ns)]
    upper = np.r_[np.tile(N.astype(float), M), np.ones(nz), np.full(ns, np.inf)]
    integrality = np.r_[np.ones(nx + nz), np.zeros(ns)]
    return milp(cost, constraints=LinearConstraint(A, lo, hi), bounds=Bounds(np.zeros(n), upper),
                integrality=integrality, options=options)
