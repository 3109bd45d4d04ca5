"""Exact optima of (task, strategy) pairs by enumeration, for teams with few robots.

A pair alone is the integer least-squares problem

    v(ŷ) = min ‖Qᵀx − ŷ‖²  over integer 0 ≤ x ≤ N   (strict: Qᵀx ≥ ŷ − ftol),

whose optimum bounds the pair in any allocation (docs/solver.md, "Pairs").  With more species
than traits Qᵀ has a kernel, the continuous relaxation is flat along it, and a pair's tree
needs many nodes to prove v (on the paper's design with 240 strategies a task, 1,000–4,000
nodes over the pairs of one team, a third to a half of its search).

Fix the counts of every species but one, s*: what is left is a convex quadratic in one
integer t = x_s*, whose best integer value lies at the floor or the ceiling of its continuous
minimiser, clipped to [lo, N_s*] where lo is the fewest robots of s* that meet the
requirements (Q ≥ 0, so more never hurts).  The pair's optimum is then a minimum over the
mesh of the other species' counts, Π_{s≠s*}(N_s + 1) points, each scored by a few vector
operations on arrays prepared once per team (the mesh's traits P, ‖P‖² and P·q_s*); per
strategy only P·ŷ and the strict requirement test are new.  s* is the species with the most
robots, which makes the mesh smallest.

Pure numpy in, numpy out; exact: the value returned is recomputed directly at the best
points, and every mesh point's candidates are compared within a window wider than the
rounding error of the expanded form, so the minimum is never missed by rounding.
"""

from __future__ import annotations

import numpy as np

# Largest mesh (points) a team is enumerated over: at 40,000 points one strict pair costs
# about 1 ms, the price of a handful of QP nodes.
ENUM_MAX = 40_000


def mesh_size(N: np.ndarray) -> int:
    """Points of the mesh that `PairEnumerator` would scan for a team N."""
    if len(N) <= 1:
        return 1
    counts = np.sort(N.astype(np.int64) + 1)[:-1]
    size = 1
    for c in counts:  # Python ints: no overflow on large teams
        size *= int(c)
    return size


class PairEnumerator:
    """Exact pair optima of one team (Q, N) in one mode, for any requirement vector ŷ.

    `fits(N)` says whether the mesh is small enough to be worth it; `solve(y)` returns
    (v(ŷ), the counts 1×S at which it is reached), v = inf and None when no count vector
    meets ŷ (strict).
    """

    def __init__(self, Q: np.ndarray, N: np.ndarray, strict: bool, ftol: float) -> None:
        self.Q, self.N, self.strict, self.ftol = Q, N.astype(np.int64), strict, ftol
        S = Q.shape[0]
        self.last = int(np.argmax(self.N)) if S else 0
        others = [s for s in range(S) if s != self.last]
        self.others = np.array(others, np.int64)
        grids = np.indices(tuple(int(self.N[s]) + 1 for s in others)) if others else None
        self.mesh = (grids.reshape(len(others), -1).T if others
                     else np.zeros((1, 0), np.int64))  # K×(S−1) counts
        self.P = self.mesh @ Q[self.others] if others else np.zeros((1, Q.shape[1]))  # K×U
        # traits by rows (U×K): reductions over a handful of traits run along the long axis
        self.PT = np.ascontiguousarray(self.P.T)
        self.PP = (self.PT * self.PT).sum(axis=0)
        self.q = Q[self.last] if S else np.zeros(Q.shape[1])  # traits of one robot of s*
        self.qq = float(self.q @ self.q)
        self.Pq = self.q @ self.PT
        self.hi = int(self.N[self.last]) if S else 0
        pos = self.q > 0  # traits that more robots of s* raise
        self._inv = np.where(pos, 1.0 / np.where(pos, self.q, 1.0), 0.0)[:, None]
        self._blind = ~pos
        # the mesh's traits projected orthogonally to q (U×K) and their squared norms
        self._proj = np.eye(Q.shape[1])
        if self.qq > 0:
            self._proj -= np.outer(self.q, self.q) / self.qq
        self.RT = np.ascontiguousarray(self._proj @ self.PT)
        self.RR = (self.RT * self.RT).sum(axis=0)
        self._scale = np.sqrt(self.PP.max(initial=0.0)) + self.hi * np.sqrt(self.qq)

    @staticmethod
    def fits(N: np.ndarray, limit: int = ENUM_MAX) -> bool:
        return mesh_size(N) <= limit

    def _lowest(self, y: np.ndarray, PT: np.ndarray) -> np.ndarray:
        """Per mesh point (columns of PT, its traits) the fewest robots of s* meeting every
        requirement (hi + 1: none).

        Strict only.  Computed by division, then corrected by testing, so that a point
        counts as feasible exactly when Qᵀx ≥ ŷ − ftol holds in floating point (the test
        `Evaluator` applies); feasibility only grows with t, since Q ≥ 0.
        """
        floor_ = (y - self.ftol)[:, None]
        need = floor_ - PT  # U×K: what s* must still supply
        lo = np.clip(np.ceil((need * self._inv).max(axis=0)), 0, self.hi + 1).astype(np.int64)
        if self._blind.any():  # traits s* does not supply must be met by the others
            lo[(need[self._blind] > 0).any(axis=0)] = self.hi + 1

        def meets(rows: np.ndarray, t: np.ndarray) -> np.ndarray:
            return ((PT[:, rows] + self.q[:, None] * t) >= floor_).all(axis=0)

        inside = lo <= self.hi
        good = ((PT + self.q[:, None] * lo) >= floor_).all(axis=0)
        up, down = np.flatnonzero(inside & ~good), np.flatnonzero(inside & good & (lo > 0))
        while len(up):  # rounding put t below the threshold: step up
            lo[up] += 1
            up = up[lo[up] <= self.hi]
            up = up[~meets(up, lo[up])]
        while len(down):  # or above it: step down while t − 1 still meets everything
            fine = meets(down, lo[down] - 1)
            down = down[fine]
            lo[down] -= 1
            down = down[lo[down] > 0]
        return lo

    def _score(self, y: np.ndarray, yy: float, rows: np.ndarray | None):
        """Per mesh point (all, or `rows`) its best value over t (expanded form, inf where
        no t meets the requirements) and that t."""
        PT = self.PT if rows is None else self.PT[:, rows]
        base = (self.PP if rows is None else self.PP[rows]) - 2.0 * (y @ PT) + yy
        proj = (self.Pq if rows is None else self.Pq[rows]) - float(y @ self.q)  # (P − ŷ)·q
        t0 = -proj / self.qq if self.qq > 0 else np.zeros_like(proj)
        lo = self._lowest(y, PT) if self.strict else np.zeros(len(base), np.int64)
        ok = lo <= self.hi
        best_t = np.zeros(len(base), np.int64)
        best_v = np.full(len(base), np.inf)
        for t in (np.floor(t0), np.ceil(t0)):
            t = np.clip(t, lo, self.hi).astype(np.int64)
            v = base + t * (2.0 * proj + t * self.qq)
            better = ok & (v < best_v)
            best_v[better], best_t[better] = v[better], t[better]
        return best_v, best_t

    def _exact(self, y: np.ndarray, rows: np.ndarray, t: np.ndarray) -> np.ndarray:
        """‖P + t q − ŷ‖² computed directly (few rows)."""
        d = self.P[rows] + t[:, None] * self.q - y
        return (d * d).sum(axis=1)

    def solve(self, y: np.ndarray, ub: float = np.inf) -> tuple[float, np.ndarray | None]:
        """v(ŷ) and a count vector (1×S) reaching it.

        `ub`, when finite, must be the value of some feasible count vector (the pair root's
        rounded point).  For a mesh point P the best over real t is the squared distance
        from ŷ to the line P + ℝq, ‖Π(P − ŷ)‖² with Π the projection orthogonal to q: the
        points where it exceeds ub cannot hold the optimum and are dropped (one product and
        a comparison over the mesh) before the requirement test, which is most of the cost.
        On na240's refined pairs a few dozen points of thousands remain.
        """
        y = np.asarray(y, float)
        yy = float(y @ y)
        # the expanded forms' rounding error is at most a few ulps of their largest term
        window = 64 * np.finfo(float).eps * (self._scale + np.sqrt(yy)) ** 2 + 1e-300
        rows = None
        if np.isfinite(ub):
            w = self._proj @ y  # Πŷ
            # ‖ΠP − Πŷ‖² ≤ ub  ⇔  ‖ΠP‖² − 2 Πŷ·ΠP ≤ ub − ‖Πŷ‖²
            rows = np.flatnonzero(self.RR - (2.0 * w) @ self.RT
                                  <= ub + 2 * window - float(w @ w))
            if not len(rows):  # only by rounding: score every point
                rows = None
        v, t = self._score(y, yy, rows)
        if not np.isfinite(v).any():
            return np.inf, None
        # Rescore directly every point within the expanded form's rounding error of the
        # minimum: one of them is the true minimiser.
        cand = np.flatnonzero(v <= v.min() + 2 * window)
        at = cand if rows is None else rows[cand]
        exact = self._exact(y, at, t[cand])
        k = int(np.argmin(exact))
        X = np.zeros((1, self.Q.shape[0]), np.int64)
        X[0, self.others] = self.mesh[at[k]]
        X[0, self.last] = t[cand[k]]
        return float(exact[k]), X
