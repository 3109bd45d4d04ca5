"""An independent brute-force solver for tiny instances: the exact solver is checked on it."""

from __future__ import annotations

import itertools

import numpy as np

from coalition_fleet.allocation.requirements import tolerance


def _splits(n: int, k: int):
    """All k-tuples of non-negative integers with sum ≤ n."""
    if k == 0:
        yield ()
        return
    for a in range(n + 1):
        for rest in _splits(n - a, k - 1):
            yield (a, *rest)


def brute_force(Q, N, Y, strict: bool) -> tuple[float, np.ndarray | None]:
    """Enumerate every assignment X (Σ_m x_m ≤ N) and every strategy: the exact optimum."""
    Q = np.asarray(Q, float)
    M, S = len(Y), len(N)
    tol = tolerance(Q, [np.asarray(y, float) for y in Y])  # the shared rule for "met"
    best, arg = np.inf, None
    for cols in itertools.product(*[list(_splits(int(N[s]), M)) for s in range(S)]):
        X = np.array(cols, dtype=np.int64).T.reshape(M, S)
        total = 0.0
        for m in range(M):
            D = np.asarray(Y[m], float) - X[m] @ Q
            err = (D**2).sum(axis=1)
            if strict:
                err = np.where((D <= tol).all(axis=1), err, np.inf)
            total += err.min()
        if total < best:
            best, arg = total, X
    return best, arg


def brute_force_lexicographic(Q, N, Y, weights=None, must=None, objective="mismatch",
                              mode="auto", rel: float = 1e-7) -> list[float]:
    """Every assignment and every choice of strategies, ranked as lexicographic.py's
    program ranks them: the optimum's value at each level (must shortfall, shortfall,
    mismatch; the first two only where they apply), within `rel` of each level's optimum.

    In auto mode the strict program comes first: if some allocation meets every
    requirement, the answer is the least weighted mismatch among those (its shortfall levels
    0).  A shortfall level whose tasks can all be met counts as 0 and keeps only allocations
    meeting them."""
    Q = np.asarray(Q, float)
    Y = [np.atleast_2d(np.asarray(y, float)) for y in Y]
    M, S = len(Y), len(N)
    w = np.ones(M) if weights is None else np.asarray(weights, float)
    tol = tolerance(Q, Y)
    rows = []  # per (X, strategies): per task (met, shortfall, mismatch)
    for cols in itertools.product(*[list(_splits(int(N[s]), M)) for s in range(S)]):
        X = np.array(cols, dtype=np.int64).T.reshape(M, S)
        per_task = []
        for m in range(M):
            D = Y[m] - X[m] @ Q
            per_task.append(((D <= tol).all(axis=1), (np.maximum(D, 0) ** 2).sum(axis=1),
                             (D ** 2).sum(axis=1)))
        for rs in itertools.product(*[range(len(y)) for y in Y]):
            rows.append([(per_task[m][0][r], per_task[m][1][r], per_task[m][2][r])
                         for m, r in enumerate(rs)])
    met = np.array([[t[0] for t in r] for r in rows])
    short = np.array([[t[1] for t in r] for r in rows]) * w
    mism = np.array([[t[2] for t in r] for r in rows]) * w
    levels = []
    if must is not None and np.any(must):
        levels.append(("shortfall", np.asarray(must, bool)))
    if objective == "shortfall-first":
        levels.append(("shortfall", np.ones(M, bool)))
    levels.append(("mismatch", np.ones(M, bool)))
    keep = np.ones(len(rows), bool)
    if mode == "auto" and met.all(axis=1).any():
        keep = met.all(axis=1)
        best = mism[keep].sum(axis=1).min()
        return [0.0 if kind == "shortfall" else float(best) for kind, _ in levels]
    out = []
    for kind, tasks in levels:
        if kind == "shortfall":
            all_met = met[:, tasks].all(axis=1)
            if (keep & all_met).any():
                keep &= all_met
                out.append(0.0)
                continue
            v = short[:, tasks].sum(axis=1)
        else:
            v = mism.sum(axis=1)
        best = v[keep].min()
        out.append(float(best))
        keep &= v <= best * (1 + rel) + rel * 1e-3
    return out
