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
    from scipy.optimize import Bounds, LinearConstraint, milp
    from scipy.sparse import coo_matrix

    S, U = Q.shape
    M = len(candidates)
    P = np.array([len(c) for c in candidates])
    nx, nz = M * S, int(P.sum())
    zoff = np.r_[0, np.cumsum(P)]
    blocks, lo, hi = [], [], []
    row = 0
    for m, Ym in enumerate(candidates):
        # Qᵀx_m − Ŷ_mᵀz_m ≥ −(ftol + SLACK), one row per trait
        r = np.repeat(row + np.arange(U), S)
        blocks.append((r, m * S + np.tile(np.arange(S), U), Q.T.ravel()))
        r = np.repeat(row + np.arange(U), P[m])
        blocks.append((r, nx + zoff[m] + np.tile(np.arange(P[m]), U), -Ym.T.ravel()))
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
    A = coo_matrix((vals, (rows, cols)), shape=(row, nx + nz)).tocsr()
    options: dict = {"node_limit": int(node_limit)}
    if time_limit_s is not None and np.isfinite(time_limit_s):
        options["time_limit"] = max(float(time_limit_s), 0.05)
    res = milp(np.zeros(nx + nz), constraints=LinearConstraint(A, lo, hi),
               bounds=Bounds(np.zeros(nx + nz), np.r_[np.tile(N.astype(float), M), np.ones(nz)]),
               integrality=np.ones(nx + nz), options=options)
    if res.status == 2:  # HiGHS: infeasible
        return Feasibility(True, None)
    if res.x is None:
        return Feasibility(False, None)
    return Feasibility(False, np.rint(res.x[:nx]).reshape(M, S).astype(np.int64))
