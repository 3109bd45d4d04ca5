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

The same mesh also settles a whole pattern (every task with its strategy) at once
(`PairEnumerator.pattern`): pricing the shared team Σ_m x_m ≤ N with multipliers λ ≥ 0
splits the count problem into one priced problem per task, h_m(x) = ‖Qᵀx − ŷ_m‖² + λᵀx, each
enumerated exactly, and only the few count vectors each task can use within the gap between
the incumbent and the priced bound are combined.

Pure numpy in, numpy out; exact: the value returned is recomputed directly at the best
points, and every mesh point's candidates are compared within a window wider than the
rounding error of the expanded form, so the minimum is never missed by rounding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Largest mesh (points) a team is enumerated over: at 40,000 points one strict pair costs
# about 1 ms, the price of a handful of QP nodes.
ENUM_MAX = 40_000
# A pattern is settled by enumeration only while each task has at most this many count
# vectors within the gap, and each step of combining them compares at most PATTERN_PAIRS
# pairs; past either the search branches as before, with the priced bound.
PATTERN_CANDIDATES = 1024
PATTERN_PAIRS = 1 << 16
# Strategies whose per-mesh-point arrays are kept, oldest dropped first: `_least`'s fewest
# robots of s* (one array) and `priced`'s μ-free terms (three). At `ENUM_MAX` points that is
# at most 20 MB and 60 MB per enumerator, which lives for one `allocate` call.
LEAST_KEPT = 64


@dataclass
class PatternVerdict:
    """What `PairEnumerator.pattern` proved about one pattern within one box.

    `bound` is Σ_m φ_m(λ) − λᵀN, a lower bound on every allocation of the box (scaled units).
    When `complete`, `X` is the best allocation of the box whose value is below the cut
    (None: there is none), so the box needs no further search; otherwise only `bound` holds.
    """

    bound: float
    complete: bool
    X: np.ndarray | None = None
    value: float = np.inf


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
        self._kept: dict[bytes, np.ndarray] = {}  # `_least`
        self._terms: dict[bytes, tuple | None] = {}  # `priced`: its μ-free terms per ŷ
        self._mesh_price: tuple[bytes, np.ndarray | None] = (b"", None)  # `priced`

    def _least(self, y: np.ndarray) -> np.ndarray:
        """`_lowest` over the whole mesh, kept per requirement vector: a tree's count nodes
        ask again and again for the same few strategies (8 % of a strict paper team's time
        went to recomputing it). At most `LEAST_KEPT` are kept, the oldest dropped first."""
        key = y.tobytes()
        least = self._kept.get(key)
        if least is None:
            if len(self._kept) >= LEAST_KEPT:
                self._kept.pop(next(iter(self._kept)))
            least = self._kept[key] = self._lowest(y, self.PT)
        return least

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

    def _priced(self, y: np.ndarray, lam_o: np.ndarray, lam_s: float, lamN: float,
                lo: np.ndarray, hi: np.ndarray):
        """h(x) = ‖Qᵀx − ŷ‖² + λᵀx over the counts lo ≤ x ≤ hi (S each) of the mesh: per mesh
        point (kept: within the box) its expanded form's terms (base + lin t + qq t²), the
        range of t = x_s* (strict: from the fewest robots meeting ŷ), its least value and
        where, and the expanded form's rounding window; None when no count meets ŷ."""
        yy = float(y @ y)
        o_lo, o_hi = lo[self.others], hi[self.others]
        rows = None
        if (o_lo > 0).any() or (o_hi < self.N[self.others]).any():
            rows = np.flatnonzero(((self.mesh >= o_lo) & (self.mesh <= o_hi)).all(axis=1))
        PT = self.PT if rows is None else self.PT[:, rows]
        mesh = self.mesh if rows is None else self.mesh[rows]
        base = ((self.PP if rows is None else self.PP[rows]) - 2.0 * (y @ PT) + yy
                + mesh @ lam_o)
        lin = 2.0 * ((self.Pq if rows is None else self.Pq[rows]) - float(y @ self.q)) + lam_s
        t_lo = np.full(len(base), int(lo[self.last]), np.int64)
        if self.strict:
            least = self._least(y)
            t_lo = np.maximum(t_lo, least if rows is None else least[rows])
        t_hi = int(min(hi[self.last], self.hi))
        ok = t_lo <= t_hi
        if not ok.any():
            return None
        t0 = -lin / (2.0 * self.qq)
        h_min = np.full(len(base), np.inf)
        t_min = np.zeros(len(base))
        for t in (np.floor(t0), np.ceil(t0)):
            t = np.clip(t, t_lo, t_hi)
            h = base + t * (lin + t * self.qq)
            better = h < h_min
            h_min[better], t_min[better] = h[better], t[better]
        h_min[~ok] = np.inf
        # the expanded form's rounding error: a few ulps of its largest term
        window = 64 * np.finfo(float).eps * ((self._scale + np.sqrt(yy)) ** 2 + lamN)
        return mesh, base, lin, t_lo, t_hi, ok, h_min, t_min, window

    def priced(self, y: np.ndarray, mu: np.ndarray) -> tuple[float, np.ndarray | None]:
        """φ(μ) = min ‖Qᵀx − ŷ‖² + μᵀx over the integer counts 0 ≤ x ≤ N (strict: meeting
        ŷ), less its rounding window so that it is a lower bound, and a count vector (S)
        reaching it (the pair problem of `lagrangian.py`, exact instead of relaxed);
        (inf, None) when no count meets ŷ."""
        mu = np.maximum(np.asarray(mu, float), 0.0)
        y = np.asarray(y, float)
        key = y.tobytes()
        terms = self._terms.get(key)
        if terms is None:  # what does not depend on μ, over the points that can meet ŷ
            if len(self._terms) >= LEAST_KEPT:
                self._terms.pop(next(iter(self._terms)))
            with np.errstate(divide="ignore", invalid="ignore"):  # qq = 0: t0 unused
                got = self._priced(y, np.zeros(len(self.others)), 0.0, 0.0,
                                   np.zeros(len(self.N), np.int64), self.N)
            if got is None:
                terms = self._terms[key] = None
            else:
                mesh, base, lin, t_lo, t_hi, ok, *_, window = got
                rows = None if ok.all() else np.flatnonzero(ok)
                keep = slice(None) if rows is None else rows
                terms = self._terms[key] = (rows, base[keep], lin[keep], t_lo[keep], window)
        if terms is None:
            return np.inf, None
        rows, base0, lin0, t_lo, window = terms
        if self._mesh_price[0] != mu.tobytes():  # μ·(the others' counts), once per μ
            self._mesh_price = (mu.tobytes(), self.mesh @ mu[self.others])
        base = base0 + (self._mesh_price[1] if rows is None else self._mesh_price[1][rows])
        lin = lin0 + float(mu[self.last])
        # the best integer t of each point is the floor of its minimiser or the next one
        # (a few vector operations over the mesh: this runs once per pair and multiplier step);
        # a species s* without traits only adds its price, so its fewest robots are best
        down = np.floor(lin * (-0.5 / self.qq)) if self.qq > 0 else np.zeros(len(base))
        up = np.minimum(np.maximum(down + 1.0, t_lo), self.hi)
        down = np.minimum(np.maximum(down, t_lo), self.hi)
        h_down = base + down * (lin + down * self.qq)
        h_up = base + up * (lin + up * self.qq)
        h = np.minimum(h_down, h_up)
        k = int(np.argmin(h))
        x = np.zeros(len(self.N))
        x[self.others] = self.mesh[k if rows is None else rows[k]]
        x[self.last] = down[k] if h_down[k] <= h_up[k] else up[k]
        window += 64 * np.finfo(float).eps * float(mu @ self.N)  # the price's own rounding
        return float(h[k]) - window, x

    def pattern(self, Y: np.ndarray, lam: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                cut: float, weights: np.ndarray | None = None) -> PatternVerdict:
        """The best allocation of the box lo ≤ X ≤ hi (M×S) with task m held to requirement
        Y[m], if its value is below `cut`.

        For any λ ≥ 0 and any allocation X of the box that fits the team,
        f(X) ≥ Σ_m h_m(x_m) − λᵀN with h_m(x) = ‖Qᵀx − ŷ_m‖² + λᵀx, so with φ_m the least h_m
        over the box's counts, LB = Σ_m φ_m − λᵀN bounds the box, and an allocation below the
        cut has Σ_m (h_m(x_m) − φ_m) ≤ cut − LB =: Δ.  Each task keeps only its counts with
        h_m − φ_m ≤ Δ (per mesh point an interval of t = x_s*, h_m being a convex quadratic
        in t), and the combinations of those whose excesses sum to at most Δ and that fit
        the team are compared exactly.  With λ the node QP's coupling duals, Δ is the QP's
        gap to the incumbent, and on the paper's design a few dozen counts per task remain.

        With task weights (`weights`, f(X) = Σ_m w_m‖Qᵀx_m − ŷ_m‖²), h_m = w_m‖·‖² + λᵀx is
        w_m times the unweighted h at the price λ / w_m: each task is priced so, and its
        values, excesses and rounding window are taken times w_m.
        """
        M, S = Y.shape[0], self.Q.shape[0]
        lam = np.asarray(lam, float)
        # a QP that failed can hand over NaN duals, which would make every comparison below
        # false and the box look empty: nothing is concluded from them
        if self.qq <= 0 or S < 1 or not np.isfinite(lam).all():
            return PatternVerdict(-np.inf, False)
        lam = np.maximum(lam, 0.0)
        lam_o, lam_s = lam[self.others], float(lam[self.last])
        lamN = float(lam @ self.N)
        tasks = []
        phi = np.zeros(M)
        window = 0.0
        wt = np.ones(M) if weights is None else np.asarray(weights, float)
        for m in range(M):
            y = np.asarray(Y[m], float)
            if weights is None:
                got = self._priced(y, lam_o, lam_s, lamN, lo[m], hi[m])
            else:  # w_m · (the unweighted h at λ / w_m)
                got = self._priced(y, lam_o / wt[m], lam_s / wt[m], lamN / wt[m], lo[m],
                                   hi[m])
            if got is None:  # no count of the box meets the task's requirements
                return PatternVerdict(np.inf, True)
            mesh, base, lin, t_lo, t_hi, ok, h_min, _, w = got
            phi[m] = h_min.min() * wt[m]
            window += w * wt[m]
            tasks.append((y, mesh, base, lin, t_lo, t_hi, ok))
        bound = float(phi.sum() - lamN)
        if not np.isfinite(bound) or not np.isfinite(window):  # overflow: prices too large
            return PatternVerdict(-np.inf, False)
        if bound - window >= cut:
            return PatternVerdict(bound, True)
        gap = cut - bound + 2 * window
        cands = []
        for m, (y, mesh, base, lin, t_lo, t_hi, ok) in enumerate(tasks):
            # qq t² + lin t + base − φ_m − Δ ≤ 0: an interval of t, widened by one each
            # side against rounding and then tested exactly
            # in the unweighted h's units (unweighted, the expression it always was)
            c = base - phi[m] - gap if weights is None else base - (phi[m] + gap) / wt[m]
            disc = lin * lin - 4.0 * self.qq * c
            keep = ok & (disc >= 0)
            root = np.sqrt(np.where(keep, disc, 0.0))
            first = np.maximum(np.ceil((-lin - root) / (2.0 * self.qq)) - 1, t_lo)
            last = np.minimum(np.floor((-lin + root) / (2.0 * self.qq)) + 1, t_hi)
            keep &= first <= last
            pts = np.flatnonzero(keep)
            n = (last[pts] - first[pts] + 1).astype(np.int64)
            total = int(n.sum())
            if total > PATTERN_CANDIDATES:
                return PatternVerdict(bound, False)
            if total == 0:
                return PatternVerdict(bound, True)
            at = np.repeat(pts, n)
            t = first[at].astype(np.int64) + (np.arange(total) - np.repeat(np.cumsum(n) - n, n))
            X = np.zeros((total, S), np.int64)
            X[:, self.others] = mesh[at]
            X[:, self.last] = t
            d = X @ self.Q - y
            g = (d * d).sum(axis=1) * wt[m]
            if self.strict:  # the test `Evaluator` applies: Qᵀx ≥ ŷ − ftol
                g = np.where((d >= -self.ftol).all(axis=1), g, np.inf)
            excess = g + X @ lam - phi[m]
            fine = excess <= gap
            if not fine.any():
                return PatternVerdict(bound, True)
            cands.append((X[fine], g[fine], excess[fine]))
        # combine task by task: partial sums of counts, values and excesses
        sum_x, sum_g, sum_e = cands[0][0], cands[0][1], cands[0][2]
        pick = np.arange(len(sum_g))[:, None]
        for Xm, gm, em in cands[1:]:
            if len(sum_e) * len(em) > PATTERN_PAIRS:
                return PatternVerdict(bound, False)
            i, j = np.nonzero(sum_e[:, None] + em[None, :] <= gap)
            x = sum_x[i] + Xm[j]
            fit = (x <= self.N).all(axis=1)
            i, j = i[fit], j[fit]
            if not len(i):
                return PatternVerdict(bound, True)
            sum_x, sum_g, sum_e = x[fit], sum_g[i] + gm[j], sum_e[i] + em[j]
            pick = np.hstack([pick[i], j[:, None]])
        k = int(np.argmin(sum_g))
        if not sum_g[k] < cut:
            return PatternVerdict(bound, True)
        best = np.array([cands[m][0][pick[k, m]] for m in range(M)])
        return PatternVerdict(bound, True, best, float(sum_g[k]))
