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
